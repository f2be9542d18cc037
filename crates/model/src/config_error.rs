//! The error of every model config check: the config field it is about (its path in the run
//! config, e.g. `model.aca.k`) and what is wrong with it.

use std::fmt;

/// A config value the model cannot be built from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    /// The field's path in the run config (`model.gcmf.heads`, `train.loss.image.…`); several
    /// fields that only clash together are named by their common section (`model`).
    pub field: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { field: field.into(), message: message.into() }
    }

    /// The same error with `section.` put before its field (a sub-config checked on its own
    /// names its fields relative to itself).
    pub fn under(self, section: &str) -> Self {
        Self { field: format!("{section}.{}", self.field), ..self }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "config field `{}`: {}", self.field, self.message)
    }
}

impl std::error::Error for ConfigError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_field_with_its_section() {
        let e = ConfigError::new("loss.image.scale_schedule", "give at least one entry").under("train");
        assert_eq!(e.field, "train.loss.image.scale_schedule");
        assert_eq!(e.to_string(), "config field `train.loss.image.scale_schedule`: give at least one entry");
    }
}
