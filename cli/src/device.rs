//! `--device` and `--threads`: the burn backend and device a command trains, samples or
//! evaluates on, chosen and opened before anything is read or written, and the CPU threads it
//! may use. A GPU is a Vulkan adapter that the driver lists as a GPU (discrete first, then
//! integrated, virtual, other); a CPU adapter (Mesa's lavapipe, llvmpipe) is taken only when
//! named (`vulkan-cpu`), never for `gpu` or `auto`. A backend this binary was not built with
//! is refused by name, never replaced by the CPU; the ranks of a data-parallel run on GPUs each
//! take the GPU of their local rank.
//!
//! The choice is a pure function of the request, the environment and the adapter list
//! ([`choose`]), tested without a GPU; only [`open_at`] touches the driver.

use std::str::FromStr;

use anyhow::Result;
use clap::Args;
use train::collective::World;

use crate::exit::UserError;

/// `--device` and `--threads`, worded once for every command that runs a model.
#[derive(Args, Debug, Clone, Copy)]
pub struct DeviceFlag {
    /// auto (a GPU if this node has one, else the CPU; BURN_DEVICE overrides it), cpu (burn's
    /// flex backend), gpu[:N] (the N-th GPU through Vulkan; wgpu[:N] is the same), vulkan-cpu
    /// (a CPU Vulkan adapter such as Mesa's lavapipe: the GPU code path run on the CPU, for
    /// tests), or cuda[:N] (refused: this tpp has no CUDA backend). Ranks of an mpirun/srun job
    /// each take the GPU of their local rank.
    #[arg(long, default_value = "auto", value_parser = DeviceArg::from_str)]
    pub device: DeviceArg,
    /// CPU threads (0 = every core; in an mpirun/srun job, the node's cores shared among its
    /// ranks). On the CPU, a training step's batch is cut across them, its parts run at once.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// What `--device` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceArg {
    /// A GPU if there is one (BURN_DEVICE first), else the CPU.
    Auto,
    /// The CPU (flex).
    Cpu,
    /// A GPU through Vulkan: the one given, else the local rank's.
    Gpu(Option<usize>),
    /// A CPU Vulkan adapter: the GPU code path on the CPU.
    VulkanCpu,
    /// A GPU through burn's CUDA backend (refused: see [`choose`]).
    Cuda(Option<usize>),
}

impl FromStr for DeviceArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, index) = match s.split_once(':') {
            Some((k, i)) => {
                let n = i
                    .parse()
                    .map_err(|_| format!("`{i}` is not a GPU index (e.g. gpu:1)"))?;
                (k, Some(n))
            }
            None => (s, None),
        };
        match (kind, index) {
            ("auto", None) => Ok(DeviceArg::Auto),
            ("cpu", None) => Ok(DeviceArg::Cpu),
            ("gpu" | "wgpu" | "vulkan", i) => Ok(DeviceArg::Gpu(i)),
            ("vulkan-cpu", None) => Ok(DeviceArg::VulkanCpu),
            ("cuda", i) => Ok(DeviceArg::Cuda(i)),
            _ => Err(format!(
                "`{s}`: expected auto, cpu, gpu, gpu:N, vulkan-cpu, cuda or cuda:N"
            )),
        }
    }
}

/// How the driver classes a Vulkan adapter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
// Only the GPU backend lists adapters; without it `choose` still reasons over the kinds (its tests).
#[cfg_attr(not(feature = "gpu"), allow(dead_code))]
pub enum AdapterKind {
    /// A discrete GPU.
    Discrete,
    /// A GPU sharing the CPU's memory.
    Integrated,
    /// A GPU of a virtual machine.
    Virtual,
    /// A device the driver does not class.
    Other,
    /// The CPU (lavapipe, llvmpipe, SwiftShader).
    Cpu,
}

impl AdapterKind {
    fn words(self) -> &'static str {
        match self {
            AdapterKind::Discrete => "discrete GPU",
            AdapterKind::Integrated => "integrated GPU",
            AdapterKind::Virtual => "virtual GPU",
            AdapterKind::Other => "other",
            AdapterKind::Cpu => "CPU",
        }
    }
}

/// One Vulkan adapter, as the driver lists it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Adapter {
    /// The device's name ("NVIDIA H100 80GB HBM3", "llvmpipe (LLVM 15.0.6, 256 bits)").
    pub name: String,
    /// Its class.
    pub kind: AdapterKind,
    /// The driver's name and version ("NVIDIA 550.54.15", "llvmpipe Mesa 22.3.6").
    pub driver: String,
}

impl std::fmt::Display for Adapter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {})", self.name, self.kind.words(), self.driver)
    }
}

/// The device a rank runs on, decided without opening one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Choice {
    /// The CPU (flex).
    Flex,
    /// A Vulkan adapter: the `index`-th adapter of its `kind` in the driver's order (what
    /// cubecl's device selector counts), and the adapter itself.
    Vulkan {
        /// Its class.
        kind: AdapterKind,
        /// Its place among the adapters of its class.
        index: usize,
        /// What the driver says of it.
        adapter: Adapter,
    },
}

/// The rank's place: whether it is one of several, its rank on its node, and how many ranks
/// share the node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Place {
    /// One of several ranks.
    pub parallel: bool,
    /// Its rank among the node's.
    pub local_rank: usize,
    /// Ranks on the node (they share its cores).
    pub local_size: usize,
}

impl Place {
    /// A single process.
    pub const ALONE: Place = Place {
        parallel: false,
        local_rank: 0,
        local_size: 1,
    };
}

const NO_GPU_BUILD: &str = "this tpp was built without its GPU backend: build it with \
     `cargo build --release --locked -p cli --features gpu` (docs/training.md, \"On a GPU node\")";

/// What a node needs for its NVIDIA GPU to be listed by Vulkan.
const NVIDIA_HINT: &str = "hint: an NVIDIA GPU is listed by Vulkan only with NVIDIA's ICD \
     (/usr/share/vulkan/icd.d/nvidia_icd.json, shipped with the driver) and libvulkan1; in a \
     container, run it with NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility (or all)";

fn listed(adapters: &[Adapter]) -> String {
    if adapters.is_empty() {
        return "none".into();
    }
    adapters
        .iter()
        .map(Adapter::to_string)
        .collect::<Vec<_>>()
        .join("; ")
}

/// The GPUs among `adapters`, in the order `gpu:N` counts them (discrete, integrated, virtual,
/// other; the driver's order within each), with each one's index among its class.
fn gpus(adapters: &[Adapter]) -> Vec<(usize, &Adapter)> {
    let mut out: Vec<(usize, &Adapter)> = adapters
        .iter()
        .enumerate()
        .filter(|(_, a)| a.kind != AdapterKind::Cpu)
        .map(|(i, a)| {
            let index = adapters[..i].iter().filter(|b| b.kind == a.kind).count();
            (index, a)
        })
        .collect();
    out.sort_by_key(|(_, a)| a.kind);
    out
}

/// The choice for `arg` (`burn_device`: the `BURN_DEVICE` variable), given whether the GPU
/// backend is built in, the Vulkan adapters this node lists and where the rank sits; and a
/// note for the log when `auto` decided.
pub fn choose(
    arg: DeviceArg,
    burn_device: Option<&str>,
    gpu_built: bool,
    adapters: &[Adapter],
    place: Place,
) -> Result<(Choice, Option<String>), String> {
    let gpu = |index: Option<usize>| -> Result<Choice, String> {
        if !gpu_built {
            return Err(NO_GPU_BUILD.into());
        }
        let list = gpus(adapters);
        if list.is_empty() {
            return Err(format!(
                "--device gpu: no GPU among this node's Vulkan adapters (found: {}); a CPU \
                 adapter is never taken for a GPU (--device vulkan-cpu names one, --device cpu \
                 runs on burn's CPU backend)\n{NVIDIA_HINT}",
                listed(adapters)
            ));
        }
        let n = match index {
            Some(n) if place.parallel => {
                return Err(format!(
                    "--device gpu:{n} in a data-parallel run: each rank takes the GPU of its \
                     local rank; give --device gpu"
                ));
            }
            Some(n) => n,
            None => place.local_rank,
        };
        let Some((index, adapter)) = list.get(n) else {
            let gpus: Vec<String> = list
                .iter()
                .enumerate()
                .map(|(i, (_, a))| format!("gpu:{i} {a}"))
                .collect();
            return Err(match place.parallel {
                true => format!(
                    "local rank {n} has no GPU of its own: this node has {} ({}); start at most \
                     that many ranks per node",
                    list.len(),
                    gpus.join("; ")
                ),
                false => format!(
                    "--device gpu:{n}: this node has {} GPU(s): {}",
                    list.len(),
                    gpus.join("; ")
                ),
            });
        };
        Ok(Choice::Vulkan {
            kind: adapter.kind,
            index: *index,
            adapter: (*adapter).clone(),
        })
    };
    let vulkan_cpu = || -> Result<Choice, String> {
        if !gpu_built {
            return Err(NO_GPU_BUILD.into());
        }
        match adapters.iter().find(|a| a.kind == AdapterKind::Cpu) {
            Some(a) => Ok(Choice::Vulkan {
                kind: AdapterKind::Cpu,
                index: 0,
                adapter: a.clone(),
            }),
            None => Err(format!(
                "--device vulkan-cpu: no CPU Vulkan adapter (found: {}); Mesa's lavapipe is one: \
                 apt-get install mesa-vulkan-drivers libvulkan1",
                listed(adapters)
            )),
        }
    };
    match arg {
        DeviceArg::Cpu => Ok((Choice::Flex, None)),
        DeviceArg::Gpu(i) => Ok((gpu(i)?, None)),
        DeviceArg::VulkanCpu => Ok((vulkan_cpu()?, None)),
        DeviceArg::Cuda(_) => Err(
            "--device cuda: this tpp has no CUDA backend (burn's needs LLVM 23 at build time: \
             docs/training.md, \"CUDA\"); NVIDIA GPUs run through --device gpu (Vulkan, which \
             NVIDIA's driver provides)"
                .into(),
        ),
        DeviceArg::Auto => match burn_device {
            Some("flex" | "cpu") => Ok((Choice::Flex, None)),
            Some("wgpu" | "gpu" | "vulkan") => Ok((gpu(None)?, None)),
            Some("vulkan-cpu") => Ok((vulkan_cpu()?, None)),
            Some(other) => Err(format!(
                "BURN_DEVICE={other}: expected flex, cpu, gpu or vulkan-cpu{}",
                if gpu_built {
                    ""
                } else {
                    " (and gpu needs a build with --features gpu)"
                }
            )),
            None if !gpu_built => Ok((Choice::Flex, None)),
            None if gpus(adapters).is_empty() => Ok((
                Choice::Flex,
                Some(format!(
                    "--device auto: no GPU among the Vulkan adapters (found: {}); running on \
                     the CPU",
                    listed(adapters)
                )),
            )),
            None => {
                let c = gpu(None)?;
                let note = match &c {
                    Choice::Vulkan { adapter, .. } => format!("--device auto: {adapter}"),
                    Choice::Flex => String::new(),
                };
                Ok((c, Some(note)))
            }
        },
    }
}

/// The threads of this process's pool: `asked`, else every core shared among the `local` ranks
/// of this node.
pub fn pool_threads(asked: usize, cores: usize, local: usize) -> usize {
    match asked {
        0 => (cores / local.max(1)).max(1),
        n => n,
    }
}

/// Sizes the thread pool that burn's CPU backend and a training step's parts run on, once per
/// process, before any computation.
fn init_threads(flag: &DeviceFlag, place: Place) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // RAYON_NUM_THREADS keeps its meaning when --threads is not given.
    if flag.threads == 0 && std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return;
    }
    let n = pool_threads(flag.threads, cores, place.local_size);
    // A second command in the same process (the tests) keeps the first pool.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global();
}

/// A device opened for a command: the burn device, its description for logs and summaries,
/// and the threads a step on it is cut across (the pool's on the CPU, 1 on a GPU, whose ops
/// are parallel already).
#[derive(Debug, Clone)]
pub struct Opened {
    /// The burn device (without autodiff).
    pub device: burn::prelude::Device,
    /// What it is, in words: "the CPU (flex, 2 threads)", or the adapter, its driver and
    /// burn's runtime for it.
    pub name: String,
    /// Threads a training step or a sampling batch is cut across.
    pub threads: usize,
}

/// The Vulkan adapters this node lists (none in a build without the GPU backend).
pub fn adapters() -> Vec<Adapter> {
    #[cfg(feature = "gpu")]
    {
        gpu::adapters()
    }
    #[cfg(not(feature = "gpu"))]
    {
        Vec::new()
    }
}

/// Opens the device `flag` names for a rank at `place`, and runs one small computation on it,
/// so that a missing driver or GPU is an error here, before anything is written. A note on
/// what `auto` chose goes to stderr unless `quiet`.
pub fn open_at(flag: &DeviceFlag, place: Place, quiet: bool) -> Result<Opened> {
    init_threads(flag, place);
    let env = std::env::var("BURN_DEVICE").ok();
    // Listing the adapters loads the Vulkan driver: only when a GPU may be chosen.
    let list = match (flag.device, env.as_deref()) {
        (DeviceArg::Cpu | DeviceArg::Cuda(_), _) | (DeviceArg::Auto, Some("flex" | "cpu")) => {
            Vec::new()
        }
        _ => adapters(),
    };
    let (choice, note) = choose(
        flag.device,
        env.as_deref(),
        cfg!(feature = "gpu"),
        &list,
        place,
    )
    .map_err(UserError)?;
    if let Some(n) = note
        && !quiet
    {
        eprintln!("tpp: {n}");
    }
    let opened = match choice {
        Choice::Flex => {
            let device = burn::prelude::Device::flex();
            let threads = rayon::current_num_threads();
            Opened {
                name: format!("the CPU (flex, {threads} threads)"),
                device,
                threads,
            }
        }
        #[cfg(feature = "gpu")]
        Choice::Vulkan {
            kind,
            index,
            adapter,
        } => gpu::open(kind, index, &adapter),
        #[cfg(not(feature = "gpu"))]
        Choice::Vulkan { .. } => unreachable!("choose refuses Vulkan without the GPU backend"),
    };
    probe(&opened)?;
    Ok(opened)
}

/// [`open_at`] for a single process.
pub fn open(flag: &DeviceFlag, quiet: bool) -> Result<Opened> {
    open_at(flag, Place::ALONE, quiet)
}

/// [`open_at`] for a rank of `world` (only rank 0 says what `auto` chose).
pub fn open_for(flag: &DeviceFlag, world: &World, quiet: bool) -> Result<Opened> {
    open_at(
        flag,
        Place {
            parallel: world.is_parallel(),
            local_rank: world.local_rank(),
            local_size: world.local_size(),
        },
        quiet || !world.is_root(),
    )
}

/// A one-element computation on the device: backends fail lazily (a GPU backend without a
/// driver panics on first use), and this makes that an error naming the device.
fn probe(opened: &Opened) -> Result<()> {
    let d = opened.device.clone();
    let ok = std::panic::catch_unwind(move || {
        let t = burn::tensor::Tensor::<1>::ones([1], &d) + 1.0;
        t.into_data().try_to_vec::<f32>().ok() == Some(vec![2.0])
    });
    match ok {
        Ok(true) => Ok(()),
        _ => Err(UserError(format!(
            "{} could not run a computation (no GPU, driver or Vulkan library there?)",
            opened.name
        ))
        .into()),
    }
}

/// The GPU backend: burn's wgpu runtime on Vulkan (WGSL kernels; SPIR-V with the `vulkan`
/// feature), with fusion and autotune.
#[cfg(feature = "gpu")]
mod gpu {
    use super::{Adapter, AdapterKind, Opened};
    use burn::tensor::DeviceKind;
    use burn::tensor::wgpu::wgpu;

    pub(super) fn adapters() -> Vec<Adapter> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let list = pollster_block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
        list.iter()
            .map(|a| {
                let info = a.get_info();
                Adapter {
                    name: info.name.clone(),
                    kind: match info.device_type {
                        wgpu::DeviceType::DiscreteGpu => AdapterKind::Discrete,
                        wgpu::DeviceType::IntegratedGpu => AdapterKind::Integrated,
                        wgpu::DeviceType::VirtualGpu => AdapterKind::Virtual,
                        wgpu::DeviceType::Cpu => AdapterKind::Cpu,
                        wgpu::DeviceType::Other => AdapterKind::Other,
                    },
                    driver: format!("{} {}", info.driver, info.driver_info)
                        .trim()
                        .to_string(),
                }
            })
            .collect()
    }

    /// Polls a future that completes without waking (wgpu's native enumeration).
    fn pollster_block_on<F: std::future::Future>(f: F) -> F::Output {
        let mut f = std::pin::pin!(f);
        let waker = std::task::Waker::noop();
        let mut cx = std::task::Context::from_waker(waker);
        loop {
            if let std::task::Poll::Ready(v) = f.as_mut().poll(&mut cx) {
                return v;
            }
            std::thread::yield_now();
        }
    }

    pub(super) fn open(kind: AdapterKind, index: usize, adapter: &Adapter) -> Opened {
        let selector = match kind {
            AdapterKind::Discrete => DeviceKind::DiscreteGpu(index),
            AdapterKind::Integrated => DeviceKind::IntegratedGpu(index),
            AdapterKind::Virtual => DeviceKind::VirtualGpu(index),
            AdapterKind::Cpu => DeviceKind::Cpu,
            // cubecl counts `Other` adapters as it counts the rest; burn's selector has no
            // such kind, so the default device (the highest-performance one) stands in.
            AdapterKind::Other => DeviceKind::DefaultDevice,
        };
        // Pinned to Vulkan where the SPIR-V compiler is built in; else wgpu's own choice of
        // API, which is Vulkan wherever it lists an adapter (the list above is Vulkan's).
        #[cfg(feature = "vulkan")]
        let device = burn::prelude::Device::vulkan(selector);
        #[cfg(not(feature = "vulkan"))]
        let device = burn::prelude::Device::wgpu(selector);
        let runtime =
            <burn::backend::Dispatch as burn::backend::Backend>::name(device.as_dispatch());
        Opened {
            name: format!("{adapter}, {runtime}"),
            device,
            threads: 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(local_rank: usize) -> Place {
        Place {
            parallel: true,
            local_rank,
            local_size: 4,
        }
    }

    fn adapter(name: &str, kind: AdapterKind) -> Adapter {
        Adapter {
            name: name.into(),
            kind,
            driver: "test 1.0".into(),
        }
    }

    fn lavapipe() -> Adapter {
        adapter("llvmpipe (LLVM 15.0.6, 256 bits)", AdapterKind::Cpu)
    }

    #[test]
    fn devices_parse_by_name_and_index() {
        assert_eq!("cpu".parse(), Ok(DeviceArg::Cpu));
        assert_eq!("auto".parse(), Ok(DeviceArg::Auto));
        assert_eq!("gpu".parse(), Ok(DeviceArg::Gpu(None)));
        assert_eq!("gpu:3".parse(), Ok(DeviceArg::Gpu(Some(3))));
        // The older spelling.
        assert_eq!("wgpu:3".parse(), Ok(DeviceArg::Gpu(Some(3))));
        assert_eq!("vulkan-cpu".parse(), Ok(DeviceArg::VulkanCpu));
        assert_eq!("cuda:0".parse(), Ok(DeviceArg::Cuda(Some(0))));
        let e = "tpu".parse::<DeviceArg>().expect_err("unknown");
        assert!(e.contains("auto, cpu, gpu"), "{e}");
        assert!("gpu:x".parse::<DeviceArg>().is_err());
        assert!("cpu:1".parse::<DeviceArg>().is_err());
        assert!("vulkan-cpu:1".parse::<DeviceArg>().is_err());
    }

    #[test]
    fn gpus_count_discrete_first_and_index_within_their_kind() {
        let node = [
            adapter("Intel UHD", AdapterKind::Integrated),
            lavapipe(),
            adapter("NVIDIA A", AdapterKind::Discrete),
            adapter("NVIDIA B", AdapterKind::Discrete),
        ];
        let pick = |arg| match choose(arg, None, true, &node, Place::ALONE) {
            Ok((
                Choice::Vulkan {
                    kind,
                    index,
                    adapter,
                },
                _,
            )) => (kind, index, adapter.name),
            other => panic!("{other:?}"),
        };
        assert_eq!(
            pick(DeviceArg::Gpu(None)),
            (AdapterKind::Discrete, 0, "NVIDIA A".into())
        );
        assert_eq!(
            pick(DeviceArg::Gpu(Some(1))),
            (AdapterKind::Discrete, 1, "NVIDIA B".into())
        );
        assert_eq!(
            pick(DeviceArg::Gpu(Some(2))),
            (AdapterKind::Integrated, 0, "Intel UHD".into())
        );
        let e = choose(DeviceArg::Gpu(Some(3)), None, true, &node, Place::ALONE)
            .expect_err("three GPUs");
        assert!(
            e.contains("3 GPU(s)") && e.contains("gpu:0 NVIDIA A"),
            "{e}"
        );
        assert_eq!(
            pick(DeviceArg::VulkanCpu),
            (AdapterKind::Cpu, 0, lavapipe().name)
        );
        // auto takes the first GPU and says which.
        let (c, note) = choose(DeviceArg::Auto, None, true, &node, Place::ALONE).expect("auto");
        assert!(matches!(
            c,
            Choice::Vulkan {
                kind: AdapterKind::Discrete,
                index: 0,
                ..
            }
        ));
        assert!(note.expect("a note").contains("NVIDIA A (discrete GPU"));
    }

    #[test]
    fn a_cpu_adapter_is_never_taken_for_a_gpu() {
        let node = [lavapipe()];
        let e = choose(DeviceArg::Gpu(None), None, true, &node, Place::ALONE).expect_err("no GPU");
        assert!(
            e.contains("llvmpipe") && e.contains("nvidia_icd.json") && e.contains("graphics"),
            "{e}"
        );
        let e = choose(DeviceArg::Gpu(None), None, true, &[], Place::ALONE).expect_err("none");
        assert!(e.contains("found: none"), "{e}");
        // auto falls back to the CPU (flex), saying why; BURN_DEVICE=gpu does not.
        let (c, note) = choose(DeviceArg::Auto, None, true, &node, Place::ALONE).expect("auto");
        assert_eq!(c, Choice::Flex);
        assert!(note.expect("a note").contains("running on the CPU"));
        assert!(choose(DeviceArg::Auto, Some("gpu"), true, &node, Place::ALONE).is_err());
        let e = choose(DeviceArg::VulkanCpu, None, true, &[], Place::ALONE).expect_err("none");
        assert!(e.contains("mesa-vulkan-drivers"), "{e}");
    }

    #[test]
    fn each_rank_takes_its_local_gpu_and_a_missing_backend_is_refused() {
        let node: Vec<Adapter> = (0..4)
            .map(|i| adapter(&format!("GPU {i}"), AdapterKind::Discrete))
            .collect();
        let one = Place::ALONE;
        assert_eq!(
            choose(DeviceArg::Cpu, None, true, &node, at(1)).map(|c| c.0),
            Ok(Choice::Flex)
        );
        // mpirun -np 4 on a node of four GPUs: rank r on GPU r, by --device gpu or auto.
        for r in 0..4 {
            for arg in [DeviceArg::Gpu(None), DeviceArg::Auto] {
                match choose(arg, None, true, &node, at(r)) {
                    Ok((Choice::Vulkan { index, .. }, _)) => assert_eq!(index, r),
                    other => panic!("{other:?}"),
                }
            }
        }
        let e = choose(DeviceArg::Gpu(None), None, true, &node, at(4)).expect_err("rank 4");
        assert!(e.contains("local rank 4 has no GPU"), "{e}");
        let e = choose(DeviceArg::Gpu(Some(1)), None, true, &node, at(0)).expect_err("index");
        assert!(e.contains("local rank"), "{e}");
        // Never a silent fall-back to the CPU.
        let e = choose(DeviceArg::Gpu(None), None, false, &node, one).expect_err("not built");
        assert!(e.contains("--features gpu"), "{e}");
        let e = choose(DeviceArg::Cuda(None), None, true, &node, one).expect_err("no cuda");
        assert!(e.contains("--device gpu"), "{e}");
        assert_eq!(
            choose(DeviceArg::Auto, Some("flex"), true, &node, at(1)).map(|c| c.0),
            Ok(Choice::Flex)
        );
        assert!(choose(DeviceArg::Auto, Some("gpu"), false, &node, one).is_err());
        assert!(choose(DeviceArg::Auto, Some("tpu"), true, &node, one).is_err());
        // A build without the GPU backend runs auto on the CPU, without a note.
        assert_eq!(
            choose(DeviceArg::Auto, None, false, &node, one),
            Ok((Choice::Flex, None))
        );
    }

    #[test]
    fn the_cpu_opens_and_computes() {
        let flag = DeviceFlag {
            device: DeviceArg::Cpu,
            threads: 0,
        };
        let d = open(&flag, true).expect("flex");
        assert!(d.name.starts_with("the CPU (flex"), "{}", d.name);
        assert_eq!(d.threads, rayon::current_num_threads());
    }

    #[test]
    fn the_pool_takes_the_given_threads_else_the_cores_shared_by_the_nodes_ranks() {
        assert_eq!(pool_threads(3, 16, 4), 3);
        assert_eq!(pool_threads(0, 16, 1), 16);
        // mpirun -np 4 on a 16-core node: 4 threads each; more ranks than cores: 1 each.
        assert_eq!(pool_threads(0, 16, 4), 4);
        assert_eq!(pool_threads(0, 2, 4), 1);
    }
}
