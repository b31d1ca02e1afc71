//! Pictures, drawn with OpenCV, one file per picture: [`render`] (`tpp inspect --render`),
//! [`plot`] (`tpp inspect --plot`), [`sheet`] (`tpp sample pose --png`), [`filmstrip`] (a
//! motion example), [`animation`] (a motion as a GIF) and [`curve`] (a training run's `loss.png`), on what [`canvas`] shares.
//!
//! The layouts are fixed and public ([`RenderLayout`], [`PlotLayout`], [`SheetLayout`],
//! [`CurveLayout`]) so that tests can check what was drawn where. Nothing here reads or writes
//! files: pictures come back as images, and [`png`] encodes them.

pub mod animation;
pub mod canvas;
pub mod curve;
pub mod filmstrip;
pub mod plot;
pub mod render;
pub mod sheet;

pub use animation::{AnimationError, AnimationLayout, animation};
pub use canvas::{PngError, View, colors, png, root_relative_joints, viewed_joints};
pub use curve::{Curve, CurveLayout, Scale, loss_curve, stack, value_curve};
pub use filmstrip::{FilmstripLayout, filmstrip};
pub use plot::{Panel, PlotData, PlotLayout, plot};
pub use render::{RenderLayout, render};
pub use sheet::{SheetLayout, sample_sheet};
