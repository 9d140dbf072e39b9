//! The crate's error type for the model path (parameters, configs, inputs, the tape). Every
//! variant names what went wrong and where (parameter name, example index, config key).
//! Nothing here panics on bad input; invariants of the tape itself are `expect`s with reasons.

/// Errors raised by the model, its parameters, configs and inputs.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A parameter name that the store does not hold.
    #[error("unknown parameter `{name}`")]
    UnknownParam {
        /// The name asked for.
        name: String,
    },
    /// A parameter loaded with the wrong shape or length.
    #[error("parameter `{name}`: expected shape {expected:?} ({expected_len} values), got {got_len} values")]
    ParamShape {
        /// The parameter's name.
        name: String,
        /// Its declared shape.
        expected: Vec<usize>,
        /// Its declared element count.
        expected_len: usize,
        /// The element count given.
        got_len: usize,
    },
    /// A flat buffer (parameters or gradients) of the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    BufferLen {
        /// Which buffer.
        what: &'static str,
        /// The expected length.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// An unknown named config.
    #[error("unknown model config `{name}` (known: tiny, small, base)")]
    UnknownConfig {
        /// The name asked for.
        name: String,
    },
    /// A config whose values do not fit together.
    #[error("invalid model config: `{key}`: {reason}")]
    InvalidConfig {
        /// The offending key.
        key: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// An override of a config field that the config does not have or cannot take.
    #[error("model.overrides.{key}: {reason}")]
    Override {
        /// The field's dotted path (`expert.layers`).
        key: String,
        /// Why it is refused.
        reason: String,
    },
    /// A training hyperparameter out of its range (the EMA's decay).
    #[error("`{name}`: {reason}")]
    BadHyperparameter {
        /// The hyperparameter.
        name: &'static str,
        /// Why it is refused.
        reason: String,
    },
    /// An example that does not fit the model's config.
    #[error("example {index}: `{field}`: {reason}")]
    BadExample {
        /// Index of the example in the micro-batch.
        index: usize,
        /// The offending field of [`crate::batch::Example`].
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// An empty micro-batch.
    #[error("empty micro-batch")]
    EmptyBatch,
    /// A non-finite loss (diverged training or corrupt parameters).
    #[error("non-finite {what} loss: {value}")]
    NonFinite {
        /// Which loss term.
        what: &'static str,
        /// Its value.
        value: f32,
    },
}
