//! [`ConfigError`]: one bad config field (which field, what value, what is allowed). A leaf
//! module, so that every section's `validate` (env, model, planner, preferences) and the config
//! that holds those sections can name it without depending on each other.

use std::fmt;

/// A configuration error: which field, what value, what is allowed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct ConfigError {
    /// Dotted path of the field, e.g. `env.frozen_lake.size`.
    pub field: String,
    /// The offending value as written (or a description of it).
    pub value: String,
    /// What would have been accepted.
    pub allowed: String,
}

impl ConfigError {
    /// A new error for `field` with `value` and the `allowed` description.
    pub fn new(
        field: impl Into<String>,
        value: impl fmt::Display,
        allowed: impl Into<String>,
    ) -> Self {
        Self {
            field: field.into(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "bad config field `{}`: got {}, allowed: {}",
            self.field, self.value, self.allowed
        )
    }
}
