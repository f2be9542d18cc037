//! Config overrides on the command line, as Hydra and yacs users expect:
//! `gaa-train --config c.toml --set train.lr=5e-4 --set data.num_workers=4`.
//!
//! Each override is `dotted.key=value` with the value in TOML syntax (`5e-4`, `true`, `[5, 15]`,
//! `"resnet34"`, `{ width = 64, height = 48 }`); a number in the path indexes an array of tables
//! (`data.train.0.root="/data/transcg"`). The overrides are applied to the file's TOML before it
//! is read, so the result is checked exactly as a file would be (unknown keys, ranges), and the
//! run's saved `config.toml` records the values used.

use toml::{Table, Value};

/// Applies `overrides` (in order) to the TOML document `text`; the error names the override.
pub fn apply(text: &str, overrides: &[String]) -> Result<String, String> {
    if overrides.is_empty() {
        return Ok(text.to_string());
    }
    let mut doc: Table = toml::from_str(text).map_err(|e| e.to_string())?;
    for o in overrides {
        let (key, value) = parse(o)?;
        set(&mut doc, &key, value).map_err(|e| format!("--set {o}: {e}"))?;
    }
    Ok(toml::to_string(&doc).expect("a TOML table"))
}

/// `a.b.c=value` → (["a", "b", "c"], value).
fn parse(o: &str) -> Result<(Vec<String>, Value), String> {
    let (key, raw) = o.split_once('=').ok_or_else(|| format!("--set {o}: expected key=value, e.g. train.lr=5e-4"))?;
    let key: Vec<String> = key.trim().split('.').map(|s| s.trim().to_string()).collect();
    if key.iter().any(String::is_empty) {
        return Err(format!("--set {o}: empty part in the key `{}`", key.join(".")));
    }
    // A value is read as the right-hand side of a TOML assignment.
    let doc: Table = toml::from_str(&format!("v = {}", raw.trim()))
        .map_err(|e| format!("--set {o}: `{}` is not a TOML value (strings need quotes): {e}", raw.trim()))?;
    Ok((key, doc["v"].clone()))
}

fn set(table: &mut Table, key: &[String], value: Value) -> Result<(), String> {
    let (first, rest) = key.split_first().expect("a non-empty key");
    if rest.is_empty() {
        table.insert(first.clone(), value);
        return Ok(());
    }
    let slot = table.entry(first.clone()).or_insert_with(|| Value::Table(Table::new()));
    set_in(slot, first, rest, value)
}

fn set_in(slot: &mut Value, name: &str, rest: &[String], value: Value) -> Result<(), String> {
    match slot {
        Value::Table(t) => set(t, rest, value),
        Value::Array(items) => {
            let (index, tail) = rest.split_first().expect("a non-empty rest");
            let i: usize = index.parse().map_err(|_| format!("`{name}` is an array: index it by number"))?;
            let len = items.len();
            let item = items.get_mut(i).ok_or_else(|| format!("`{name}` has {len} entries, no entry {i}"))?;
            if tail.is_empty() {
                *item = value;
                Ok(())
            } else {
                set_in(item, index, tail, value)
            }
        }
        _ => Err(format!("`{name}` is a value, not a table")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_keys_and_arrays_of_tables() {
        let text = "[train]\nlr = 1e-3\n\n[[data.train]]\nkind = \"synthetic\"\nscenes = 8\n";
        let sets = ["train.lr=5e-4", "train.lr_milestones = [2, 4]", "data.train.0.scenes=3", "data.num_workers=4"];
        let out = apply(text, &sets.map(String::from)).unwrap();
        let t: Table = toml::from_str(&out).unwrap();
        assert_eq!(t["train"]["lr"].as_float(), Some(5e-4));
        assert_eq!(t["train"]["lr_milestones"].as_array().unwrap().len(), 2);
        assert_eq!(t["data"]["train"][0]["scenes"].as_integer(), Some(3));
        assert_eq!(t["data"]["train"][0]["kind"].as_str(), Some("synthetic"));
        assert_eq!(t["data"]["num_workers"].as_integer(), Some(4));
    }

    #[test]
    fn bad_overrides_name_themselves() {
        let text = "[train]\nlr = 1e-3\n";
        let err = |o: &str| apply(text, &[o.to_string()]).unwrap_err();
        assert!(err("train.lr").contains("key=value"));
        assert!(err("train.encoder=resnet34").contains("strings need quotes"));
        assert!(err("train..lr=1").contains("empty part"));
        assert!(err("train.lr.x=1").contains("`lr` is a value"));
        let two = "[[data.train]]\nkind = \"synthetic\"\n";
        let e = apply(two, &["data.train.5.scenes=1".to_string()]).unwrap_err();
        assert!(e.contains("--set data.train.5.scenes=1") && e.contains("no entry 5"), "{e}");
        let e = apply(two, &["data.train.first.scenes=1".to_string()]).unwrap_err();
        assert!(e.contains("index it by number"), "{e}");
    }
}
