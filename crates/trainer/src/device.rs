//! Device selection for every binary: `--device flex|ndarray|wgpu[:N]|wgpu-cpu|auto`, or a
//! comma-separated list of them for multi-device training.
//!
//! Burn 0.22 picks the backend at run time from a [`Device`]; cargo features decide which
//! backends are compiled in. `flex` and `ndarray` are always built; `wgpu` needs the `wgpu`
//! feature of this crate.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;
#[cfg(feature = "wgpu")]
use burn::tensor::DeviceKind;
use thiserror::Error;

/// One device named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DeviceSpec {
    /// wgpu if it is compiled in and finds an adapter, otherwise flex.
    Auto,
    /// The pure-Rust CPU backend (the default CPU backend).
    Flex,
    /// The ndarray CPU backend (deprecated upstream, kept working and tested here).
    NdArray,
    /// wgpu on its preferred adapter (`wgpu`), or the N-th discrete GPU (`wgpu:N`).
    Wgpu(Option<usize>),
    /// wgpu on a software (CPU) adapter, e.g. Mesa lavapipe. Slow; for testing the GPU path.
    WgpuCpu,
}

/// Why a device name could not be used.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DeviceError {
    #[error("unknown device `{0}`: expected flex, ndarray, wgpu, wgpu:N, wgpu-cpu or auto")]
    Unknown(String),
    #[error("device `{0}` needs the GPU backend, which this build lacks: rebuild with `--features trainer/wgpu`")]
    NotCompiled(String),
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
            other => match other.strip_prefix("wgpu:").map(str::parse::<usize>) {
                Some(Ok(n)) => Self::Wgpu(Some(n)),
                _ => return Err(DeviceError::Unknown(s.trim().to_string())),
            },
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

/// Whether this build contains the wgpu backend.
pub const fn wgpu_compiled() -> bool {
    cfg!(feature = "wgpu")
}

impl DeviceSpec {
    /// The concrete spec `Auto` stands for on this machine (others are returned unchanged).
    pub fn resolve(&self) -> DeviceSpec {
        match self {
            Self::Auto if wgpu_adapter_present() => Self::Wgpu(None),
            Self::Auto => Self::Flex,
            other => other.clone(),
        }
    }

    /// The Burn device (without autodiff; call `.autodiff()` for training).
    pub fn device(&self) -> Result<Device, DeviceError> {
        match self.resolve() {
            Self::Flex => Ok(Device::flex()),
            #[allow(deprecated)]
            Self::NdArray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(None) => Ok(Device::wgpu(DeviceKind::DefaultDevice)),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(Some(n)) => Ok(Device::wgpu(DeviceKind::DiscreteGpu(n))),
            #[cfg(feature = "wgpu")]
            Self::WgpuCpu => Ok(Device::wgpu(DeviceKind::Cpu)),
            other => Err(DeviceError::NotCompiled(other.to_string())),
        }
    }
}

impl DeviceSpec {
    /// Parses `name` (one device), opens it, and unless `quiet` prints on stderr what the run
    /// uses, and for `auto` why: the binaries' first line, so a log says which backend ran.
    pub fn open(name: &str, quiet: bool) -> Result<Device, DeviceError> {
        let spec: DeviceSpec = name.parse()?;
        let device = spec.device()?;
        if !quiet {
            eprintln!("device: {}", spec.describe());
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
            Self::Auto => "auto".to_string(),
        };
        match (self, self.resolve()) {
            (Self::Auto, r @ Self::Wgpu(_)) => format!("{} (auto: a wgpu adapter was found)", what(&r)),
            (Self::Auto, r) if wgpu_compiled() => format!("{} (auto: wgpu found no adapter)", what(&r)),
            (Self::Auto, r) => format!(
                "{} (auto: this build has no GPU backend; rebuild with `--features trainer/wgpu` for one)",
                what(&r)
            ),
            (s, _) => what(s),
        }
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_adapter_present() -> bool {
    use burn::tensor::DeviceType;
    !Device::enumerate(DeviceType::Wgpu).is_empty()
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_adapter_present() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print_back() {
        for name in ["flex", "ndarray", "wgpu", "wgpu:1", "wgpu-cpu", "auto"] {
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
        let e = parse_device_list("flex,cuda").unwrap_err();
        assert_eq!(e, DeviceError::Unknown("cuda".into()));
        assert!(e.to_string().contains("`cuda`"));
        assert!("wgpu:x".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn the_description_names_the_backend() {
        assert_eq!(DeviceSpec::Flex.describe(), "flex (CPU, pure Rust)");
        assert!(DeviceSpec::Auto.describe().contains("(auto: "), "{}", DeviceSpec::Auto.describe());
        assert_eq!(DeviceSpec::open("flex", true).unwrap(), Device::flex());
        assert!(DeviceSpec::open("cuda", true).is_err());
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
}
