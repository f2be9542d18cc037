//! `--device` for every binary: clap's parser of the device names of [`infer::device`], which
//! holds what they mean and how each is opened.

use std::ffi::OsStr;

use clap::builder::{PossibleValue, TypedValueParser};
use clap::error::ErrorKind;
pub use infer::device::*;

/// Clap's parser of `--device`: the help lists [`DEVICE_NAMES`], and an unknown name is a usage
/// error (exit status 2) that names the accepted ones. With `value_delimiter = ','` on a
/// `Vec<DeviceSpec>` it parses a device list.
#[derive(Clone, Copy, Debug, Default)]
pub struct DeviceArg;

impl TypedValueParser for DeviceArg {
    type Value = DeviceSpec;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<DeviceSpec, clap::Error> {
        let flag = arg.map_or("--device".to_string(), |a| format!("--{}", a.get_id()));
        let text = value.to_string_lossy();
        text.parse::<DeviceSpec>().map_err(|e| {
            clap::Error::raw(ErrorKind::InvalidValue, format!("invalid value `{text}` for `{flag}`: {e}\n"))
                .with_cmd(cmd)
        })
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        Some(Box::new(DEVICE_NAMES.iter().map(|(name, help)| PossibleValue::new(*name).help(*help))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Cli {
        #[arg(long, default_value = "auto", value_parser = DeviceArg)]
        device: DeviceSpec,
        #[arg(long, default_value = "flex", value_parser = DeviceArg, value_delimiter = ',')]
        devices: Vec<DeviceSpec>,
    }

    #[test]
    fn clap_parses_device_names_and_lists_the_accepted_ones() {
        use clap::{CommandFactory, Parser};
        let cli = Cli::try_parse_from(["x", "--device", "wgpu:1", "--devices", "wgpu:0,ndarray"]).unwrap();
        assert_eq!(cli.device, DeviceSpec::Wgpu(Some(1)));
        assert_eq!(cli.devices, vec![DeviceSpec::Wgpu(Some(0)), DeviceSpec::NdArray]);
        assert_eq!(Cli::try_parse_from(["x"]).unwrap().device, DeviceSpec::Auto);
        let e = Cli::try_parse_from(["x", "--device", "tpu"]).err().unwrap();
        assert_eq!(e.exit_code(), 2);
        let text = e.to_string();
        assert!(text.contains("`tpu`") && text.contains("wgpu-cpu") && text.contains("cuda:N"), "{text}");
        let help = Cli::command().render_long_help().to_string();
        for (name, _) in DEVICE_NAMES {
            assert!(help.contains(name), "{name} missing from:\n{help}");
        }
    }
}
