//! The reasons an `index.csv` row, an example or a text line did not become (part of) an
//! example: a closed set, each with the code `rejected.parquet` records.

/// Why an `index.csv` row, an example or a text line did not become (part of) an example.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// The `index.csv` record cannot be read.
    BadIndexRow,
    /// The source has no SMPL parameters (HumanAct12 ships joint positions only).
    NoSmpl,
    /// The AMASS file (or its dataset folder) is not in `--amass`.
    MissingSource,
    /// The source file cannot be read, lacks an array, or holds NaN.
    UnreadableSource,
    /// The source runs at under 20 fps (HumanML3D's stride would be 0).
    LowFrameRate,
    /// `start_frame:end_frame` lies outside the trimmed, down-sampled clip.
    BadFrameRange,
    /// `source_path` or `new_name` names a file outside its folder: absolute, `..` out of it,
    /// or a symbolic link that leads out (nothing outside the input folders is read).
    BadPath,
    /// No `texts/<name>.txt`.
    MissingText,
    /// The text file cannot be used: not UTF-8, larger than 1 MiB, not a regular file, or a
    /// read error.
    BadText,
    /// A text line that is not `caption#tokens#start#end` (the other lines are used).
    BadTextLine,
    /// No usable caption line.
    NoCaption,
    /// Fewer frames than the minimum (40 at 20 fps).
    TooShort,
    /// At least the maximum of frames (200 at 20 fps).
    TooLong,
}

impl Reason {
    /// Every reason, in a fixed order.
    pub const ALL: [Reason; 13] = [
        Reason::BadIndexRow,
        Reason::NoSmpl,
        Reason::BadPath,
        Reason::MissingSource,
        Reason::UnreadableSource,
        Reason::LowFrameRate,
        Reason::BadFrameRange,
        Reason::MissingText,
        Reason::BadText,
        Reason::BadTextLine,
        Reason::NoCaption,
        Reason::TooShort,
        Reason::TooLong,
    ];

    /// The code written to `rejected.parquet` and the manifest.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::BadIndexRow => "bad_index_row",
            Reason::NoSmpl => "no_smpl",
            Reason::MissingSource => "missing_source",
            Reason::UnreadableSource => "unreadable_source",
            Reason::LowFrameRate => "low_frame_rate",
            Reason::BadFrameRange => "bad_frame_range",
            Reason::BadPath => "bad_path",
            Reason::MissingText => "missing_text",
            Reason::BadText => "bad_text",
            Reason::BadTextLine => "bad_text_line",
            Reason::NoCaption => "no_caption",
            Reason::TooShort => "too_short",
            Reason::TooLong => "too_long",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_reason_has_its_own_snake_case_code() {
        let codes: std::collections::BTreeSet<&str> =
            Reason::ALL.iter().map(|r| r.as_str()).collect();
        assert_eq!(codes.len(), Reason::ALL.len(), "two reasons share a code");
        for c in codes {
            assert!(
                !c.is_empty() && c.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'),
                "{c}"
            );
        }
    }
}
