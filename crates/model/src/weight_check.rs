//! The one check of weights set from a file (published weights, an exported network, a parity
//! fixture): after Burn's `ModuleSnapshot::apply`/`load_from`, no tensor may have failed to fit,
//! none of the file may be left over, and none of the module may keep its initialisation unless
//! the caller allows it. Each failure is an error naming the first few tensors.
//! [`load_pytorch_named`] is the one way a `.safetensors` file with PyTorch's names and
//! conventions is read into a module (an exported network, a parity fixture).

use burn::store::{ApplyResult, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};

/// The first few names of a list, and how many more.
pub fn list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = names.iter().take(SHOWN).map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    s
}

/// `Ok` when `result` set every tensor of the module (except those `may_keep_init` accepts by
/// path) from the file and used every tensor of the file; otherwise the message.
pub fn check_applied(result: &ApplyResult, may_keep_init: impl Fn(&str) -> bool) -> Result<(), String> {
    if !result.errors.is_empty() {
        let errors: Vec<String> = result.errors.iter().map(|e| e.to_string()).collect();
        return Err(format!("tensors that do not fit: {}", list(&errors)));
    }
    let missing: Vec<String> =
        result.missing.iter().map(|(path, _)| path.clone()).filter(|p| !may_keep_init(p)).collect();
    if !missing.is_empty() {
        return Err(format!("{} tensor(s) of the network not in the file: {}", missing.len(), list(&missing)));
    }
    if !result.unused.is_empty() {
        let n = result.unused.len();
        return Err(format!("{n} tensor(s) of the file with no place in the network: {}", list(&result.unused)));
    }
    Ok(())
}

/// Sets every tensor of `module` from `store`, a safetensors file whose tensors carry PyTorch's
/// names and conventions (linear weights `[out, in]`, norms' `weight`/`bias`, translated by
/// Burn's adapter; any key remapping or enum-variant rule is the caller's, set on `store`), and
/// checks the outcome with [`check_applied`]: every tensor of the module set, every tensor of
/// the file used. Burn's own validation is off so that the message names the first few
/// mismatches instead of spelling out all of them.
pub fn load_pytorch_named<M: ModuleSnapshot>(module: &mut M, store: SafetensorsStore) -> Result<(), String> {
    let mut store = store.with_from_adapter(PyTorchToBurnAdapter).validate(false).allow_partial(true);
    let result = module.load_from(&mut store).map_err(|e| format!("does not fit the configured model: {e}"))?;
    check_applied(&result, |_| false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_lists_are_cut_and_counted() {
        let names: Vec<String> = (0..11).map(|i| format!("t{i}")).collect();
        assert_eq!(list(&names[..2]), "`t0`, `t1`");
        assert!(list(&names).ends_with("`t7` and 3 more"), "{}", list(&names));
    }
}
