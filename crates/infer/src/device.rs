//! Device selection: `flex|ndarray|wgpu[:N]|wgpu-cpu|cuda[:N]|auto`, or a comma-separated list
//! of them for multi-device training; what every binary's `--device` and the Python module's
//! `device=` take.
//!
//! Burn 0.22 picks the backend at run time from a [`Device`]; cargo features decide which
//! backends are compiled in. `flex` and `ndarray` are always built; `wgpu` needs the `wgpu`
//! feature of this crate and `cuda` its `cuda` feature (Burn's CUDA backend, which loads the
//! NVIDIA driver's `libcuda` when a CUDA device is first asked for). CI type-checks the CUDA code
//! (`DOCS_RS=1 cargo check --features trainer/cuda`, the last step of `scripts/test.sh`) but
//! cannot build it, because Burn 0.22.1's CUDA stack downloads LLVM at build time (docs/devices.md,
//! "CUDA").

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;
#[cfg(feature = "wgpu")]
use burn::tensor::DeviceKind;
use thiserror::Error;

/// One device named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DeviceSpec {
    /// CUDA, then wgpu on a hardware adapter, where compiled in and found; otherwise flex. A
    /// software adapter (Mesa's lavapipe or llvmpipe, SwiftShader: wgpu reports them as CPU
    /// devices) is skipped: flex is much faster on the same CPU.
    Auto,
    /// The pure-Rust CPU backend (the default CPU backend).
    Flex,
    /// The ndarray CPU backend (deprecated upstream, kept working and tested here).
    NdArray,
    /// wgpu on its preferred adapter (`wgpu`), or the N-th discrete GPU (`wgpu:N`).
    Wgpu(Option<usize>),
    /// wgpu on a software (CPU) adapter, e.g. Mesa lavapipe. Slow; for testing the GPU path.
    WgpuCpu,
    /// Burn's CUDA backend on its default GPU (`cuda`) or on GPU N (`cuda:N`).
    Cuda(Option<usize>),
}

/// Why a device name could not be used.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DeviceError {
    #[error("unknown device `{0}`: expected flex, ndarray, wgpu, wgpu:N, wgpu-cpu, cuda, cuda:N or auto")]
    Unknown(String),
    #[error("device `{0}` needs a backend this build lacks: rebuild with `--features trainer/{1}`")]
    NotCompiled(String, &'static str),
    #[error("device `{0}`: {1}")]
    Unavailable(String, String),
    #[error("empty device list: name at least one device")]
    Empty,
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let name = s.trim().to_ascii_lowercase();
        Ok(match name.as_str() {
            "auto" => Self::Auto,
            "flex" => Self::Flex,
            "ndarray" => Self::NdArray,
            "wgpu" => Self::Wgpu(None),
            "wgpu-cpu" => Self::WgpuCpu,
            "cuda" => Self::Cuda(None),
            other => {
                let index = |prefix: &str| other.strip_prefix(prefix).and_then(|n| n.parse::<usize>().ok());
                match (index("wgpu:"), index("cuda:")) {
                    (Some(n), _) => Self::Wgpu(Some(n)),
                    (_, Some(n)) => Self::Cuda(Some(n)),
                    _ => return Err(DeviceError::Unknown(s.trim().to_string())),
                }
            }
        })
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => write!(f, "auto"),
            Self::Flex => write!(f, "flex"),
            Self::NdArray => write!(f, "ndarray"),
            Self::Wgpu(None) => write!(f, "wgpu"),
            Self::Wgpu(Some(n)) => write!(f, "wgpu:{n}"),
            Self::WgpuCpu => write!(f, "wgpu-cpu"),
            Self::Cuda(None) => write!(f, "cuda"),
            Self::Cuda(Some(n)) => write!(f, "cuda:{n}"),
        }
    }
}

/// Parses `flex`, `wgpu:0,wgpu:1`, …: one spec per comma-separated entry.
pub fn parse_device_list(s: &str) -> Result<Vec<DeviceSpec>, DeviceError> {
    let specs = s.split(',').filter(|p| !p.trim().is_empty()).map(str::parse).collect::<Result<Vec<_>, _>>()?;
    if specs.is_empty() {
        return Err(DeviceError::Empty);
    }
    Ok(specs)
}

/// The accepted device names, with what each means (the `--device` help of every binary).
pub const DEVICE_NAMES: [(&str, &str); 8] = [
    ("auto", "cuda, then wgpu on a hardware GPU, where built in and found; else flex"),
    ("flex", "the pure-Rust CPU backend"),
    ("ndarray", "the ndarray CPU backend"),
    ("wgpu", "wgpu on its preferred adapter (needs --features trainer/wgpu)"),
    ("wgpu:N", "wgpu on the N-th discrete GPU, e.g. wgpu:0"),
    ("wgpu-cpu", "wgpu on a software adapter (Mesa lavapipe), for testing the GPU path"),
    ("cuda", "Burn's CUDA backend on the default GPU (needs --features trainer/cuda)"),
    ("cuda:N", "CUDA GPU N, e.g. cuda:1"),
];

/// The ndarray CPU device. Burn 0.22 deprecates its ndarray backend in favour of flex; our users
/// name it, so it stays built and tested, and this is the one place of the trainer (its binaries,
/// tests and benchmarks) that acknowledges the deprecation.
pub fn ndarray_device() -> Device {
    #[allow(deprecated)]
    Device::ndarray()
}

/// Whether this build contains the wgpu backend.
pub const fn wgpu_compiled() -> bool {
    cfg!(feature = "wgpu")
}

/// Whether this build contains the CUDA backend.
pub const fn cuda_compiled() -> bool {
    cfg!(feature = "cuda")
}

impl DeviceSpec {
    /// The concrete spec `Auto` stands for on this machine (others are returned unchanged).
    pub fn resolve(&self) -> DeviceSpec {
        match self {
            Self::Auto if cuda_device_count() > 0 => Self::Cuda(None),
            Self::Auto if wgpu_adapters().hardware => Self::Wgpu(None),
            Self::Auto => Self::Flex,
            other => other.clone(),
        }
    }

    /// The Burn device (without autodiff; call `.autodiff()` for training).
    pub fn device(&self) -> Result<Device, DeviceError> {
        match self.resolve() {
            Self::Flex => Ok(Device::flex()),
            Self::NdArray => Ok(ndarray_device()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(None) => Ok(Device::wgpu(DeviceKind::DefaultDevice)),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(Some(n)) => Ok(Device::wgpu(DeviceKind::DiscreteGpu(n))),
            #[cfg(feature = "wgpu")]
            Self::WgpuCpu => Ok(Device::wgpu(DeviceKind::Cpu)),
            #[cfg(feature = "cuda")]
            spec @ Self::Cuda(index) => {
                // Asked first: Burn's CUDA backend panics on first use where there is no driver.
                let count = cuda_device_count();
                match index {
                    _ if count == 0 => Err(DeviceError::Unavailable(
                        spec.to_string(),
                        "no CUDA device found (no NVIDIA driver, or its libcuda cannot be loaded)".to_string(),
                    )),
                    Some(n) if n >= count => Err(DeviceError::Unavailable(
                        spec.to_string(),
                        format!("this machine has {count} CUDA device(s), numbered from 0"),
                    )),
                    Some(n) => Ok(Device::cuda(n)),
                    None => Ok(Device::cuda(burn::tensor::DeviceIndex::Default)),
                }
            }
            #[cfg(not(feature = "cuda"))]
            Self::Cuda(_) => Err(DeviceError::NotCompiled(self.to_string(), "cuda")),
            other => Err(DeviceError::NotCompiled(other.to_string(), "wgpu")),
        }
    }
}

impl DeviceSpec {
    /// Opens the device, and unless `quiet` prints on stderr what the run uses, and for `auto`
    /// why: the binaries' first line, so a log says which backend ran.
    pub fn open(&self, quiet: bool) -> Result<Device, DeviceError> {
        let device = self.device()?;
        if !quiet {
            eprintln!("device: {}", self.describe());
        }
        Ok(device)
    }

    /// What this spec runs on here, in words (for `auto`, with the reason of its choice).
    pub fn describe(&self) -> String {
        let what = |s: &DeviceSpec| match s {
            Self::Flex => "flex (CPU, pure Rust)".to_string(),
            Self::NdArray => "ndarray (CPU)".to_string(),
            Self::Wgpu(None) => "wgpu, its preferred adapter".to_string(),
            Self::Wgpu(Some(n)) => format!("wgpu, discrete GPU {n}"),
            Self::WgpuCpu => "wgpu on a software (CPU) adapter".to_string(),
            Self::Cuda(None) => "CUDA, the default GPU".to_string(),
            Self::Cuda(Some(n)) => format!("CUDA, GPU {n}"),
            Self::Auto => "auto".to_string(),
        };
        match (self, self.resolve()) {
            (Self::Auto, r @ Self::Cuda(_)) => format!("{} (auto: a CUDA device was found)", what(&r)),
            (Self::Auto, r @ Self::Wgpu(_)) => format!("{} (auto: a wgpu GPU adapter was found)", what(&r)),
            (Self::Auto, r) if wgpu_adapters().software.is_some() => format!(
                "{} (auto: no CUDA device, and the only wgpu adapter is a software one, {}, which is \
                 far slower than flex on the same CPU; `--device wgpu` uses it anyway)",
                what(&r),
                wgpu_adapters().software.unwrap_or_default()
            ),
            (Self::Auto, r) if wgpu_compiled() || cuda_compiled() => {
                format!("{} (auto: no CUDA device and no wgpu adapter found)", what(&r))
            }
            (Self::Auto, r) => format!(
                "{} (auto: this build has no GPU backend; rebuild with `--features trainer/wgpu` or \
                 `--features trainer/cuda` for one)",
                what(&r)
            ),
            (s, _) => what(s),
        }
    }
}

/// The wgpu adapters of this machine, as `auto` sees them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WgpuAdapters {
    /// At least one adapter that is not a CPU device (a GPU).
    pub hardware: bool,
    /// A software adapter's name (lavapipe, llvmpipe, SwiftShader: what wgpu reports as a CPU
    /// device), where there is one.
    pub software: Option<String>,
}

/// Asks wgpu once per process (listing the adapters opens none; naming the software one opens
/// it) and keeps the answer.
pub fn wgpu_adapters() -> WgpuAdapters {
    static ADAPTERS: std::sync::OnceLock<WgpuAdapters> = std::sync::OnceLock::new();
    ADAPTERS.get_or_init(probe_wgpu).clone()
}

#[cfg(feature = "wgpu")]
fn probe_wgpu() -> WgpuAdapters {
    use burn::tensor::DeviceType;
    let cpu = Device::wgpu(DeviceKind::Cpu);
    let devices: Vec<Device> = Device::enumerate(DeviceType::Wgpu).into_iter().collect();
    let software = devices
        .iter()
        .find(|d| **d == cpu)
        .map(|d| d.identity().map_or_else(|| "a CPU device".to_string(), |id| format!("`{}`", id.name)));
    for d in &devices {
        let name = d.identity().map_or_else(|| "(no name)".to_string(), |id| id.name.clone());
        let kind = if *d == cpu { "software (CPU)" } else { "hardware" };
        tracing::debug!("wgpu adapter: {name}, {kind}");
    }
    WgpuAdapters { hardware: devices.iter().any(|d| *d != cpu), software }
}

#[cfg(not(feature = "wgpu"))]
fn probe_wgpu() -> WgpuAdapters {
    WgpuAdapters::default()
}

/// The CUDA devices on this machine: 0 without an NVIDIA driver (Burn asks whether `libcuda`
/// loads before counting) or in a build without the `cuda` feature.
pub fn cuda_device_count() -> usize {
    #[cfg(feature = "cuda")]
    {
        use burn::tensor::DeviceType;
        Device::enumerate(DeviceType::Cuda).len()
    }
    #[cfg(not(feature = "cuda"))]
    0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print_back() {
        for name in ["flex", "ndarray", "wgpu", "wgpu:1", "wgpu-cpu", "cuda", "cuda:2", "auto"] {
            let spec: DeviceSpec = name.parse().unwrap();
            assert_eq!(spec.to_string(), name);
        }
        assert_eq!(" FLEX ".parse::<DeviceSpec>().unwrap(), DeviceSpec::Flex);
    }

    #[test]
    fn lists_and_bad_names() {
        assert_eq!(
            parse_device_list("wgpu:0,wgpu:1").unwrap(),
            vec![DeviceSpec::Wgpu(Some(0)), DeviceSpec::Wgpu(Some(1))]
        );
        assert_eq!(parse_device_list("flex, ndarray").unwrap(), vec![DeviceSpec::Flex, DeviceSpec::NdArray]);
        assert_eq!(parse_device_list(" , ").unwrap_err(), DeviceError::Empty);
        assert_eq!(
            parse_device_list("cuda:0,cuda:1").unwrap(),
            vec![DeviceSpec::Cuda(Some(0)), DeviceSpec::Cuda(Some(1))]
        );
        let e = parse_device_list("flex,tpu").unwrap_err();
        assert_eq!(e, DeviceError::Unknown("tpu".into()));
        assert!(e.to_string().contains("`tpu`"));
        assert!("wgpu:x".parse::<DeviceSpec>().is_err());
        assert!("cuda:-1".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn the_description_names_the_backend() {
        assert_eq!(DeviceSpec::Flex.describe(), "flex (CPU, pure Rust)");
        assert!(DeviceSpec::Auto.describe().contains("(auto: "), "{}", DeviceSpec::Auto.describe());
        assert_eq!(DeviceSpec::Flex.open(true).unwrap(), Device::flex());
    }

    #[test]
    fn cpu_devices_always_resolve() {
        assert!(DeviceSpec::Flex.device().is_ok());
        assert!(DeviceSpec::NdArray.device().is_ok());
        if !wgpu_compiled() {
            assert_eq!(DeviceSpec::Auto.resolve(), DeviceSpec::Flex);
            let e = DeviceSpec::WgpuCpu.device().unwrap_err();
            assert!(e.to_string().contains("--features trainer/wgpu"), "{e}");
            assert!(DeviceSpec::Auto.describe().contains("rebuild with `--features trainer/wgpu`"));
        }
    }

    /// Without the `cuda` feature the error names it; with it, on a machine without an NVIDIA
    /// driver (CI's), every CUDA name is an error saying so instead of Burn's panic on first use;
    /// on a machine with GPUs an index past the last one says how many there are.
    #[test]
    fn cuda_names_a_missing_backend_or_device() {
        let error = |spec: DeviceSpec| spec.device().map(|_| ()).unwrap_err().to_string();
        if !cuda_compiled() {
            assert!(error(DeviceSpec::Cuda(None)).contains("--features trainer/cuda"));
            return;
        }
        let count = cuda_device_count();
        if count == 0 {
            for spec in [DeviceSpec::Cuda(None), DeviceSpec::Cuda(Some(0))] {
                let e = error(spec.clone());
                assert!(e.contains(&format!("`{spec}`")) && e.contains("no CUDA device found"), "{e}");
            }
            assert_ne!(DeviceSpec::Auto.resolve(), DeviceSpec::Cuda(None));
        } else {
            assert!(error(DeviceSpec::Cuda(Some(count))).contains(&format!("has {count} CUDA device(s)")));
            assert_eq!(DeviceSpec::Auto.resolve(), DeviceSpec::Cuda(None));
        }
    }

    /// `auto` never picks a software adapter: on a machine whose only wgpu adapter is a CPU
    /// device (Mesa's lavapipe, as in CI) it falls back to flex and says which adapter it
    /// skipped and how to use it anyway; where a GPU adapter exists it takes wgpu.
    #[cfg(feature = "wgpu")]
    #[test]
    fn auto_skips_software_adapters() {
        if cuda_device_count() > 0 {
            return;
        }
        let adapters = wgpu_adapters();
        let said = DeviceSpec::Auto.describe();
        eprintln!("device: {said}");
        if adapters.hardware {
            assert_eq!(DeviceSpec::Auto.resolve(), DeviceSpec::Wgpu(None), "{said}");
            return;
        }
        let skipped = adapters.software.expect("the wgpu tests need an adapter: lavapipe at least");
        assert_eq!(DeviceSpec::Auto.resolve(), DeviceSpec::Flex);
        assert!(said.starts_with("flex") && said.contains(&skipped) && said.contains("--device wgpu"), "{said}");
        assert_eq!(DeviceSpec::Wgpu(None).resolve(), DeviceSpec::Wgpu(None), "wgpu is still there when asked");
    }
}
