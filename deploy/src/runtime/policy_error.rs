//! What can go wrong loading or running a policy (its own module: the keyframe adapter and
//! the policy wrapper both return it).

/// Errors of loading or running a policy; each names what and where.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// The export did not verify or could not be read (unsigned, tampered, missing file).
    #[error("policy {dir}: {source}")]
    Verify {
        /// The policy directory.
        dir: String,
        /// What the checkpoint crate refused.
        #[source]
        source: Box<joyra_checkpoint::Error>,
    },
    /// A JSON part of the export does not parse as what it must be.
    #[error("policy {dir}: {part} is not valid: {why}")]
    Part {
        /// The policy directory.
        dir: String,
        /// Which part (`model_config.json`, …).
        part: &'static str,
        /// Why.
        why: String,
    },
    /// The policy's action space does not fit the robot.
    #[error("policy {digest}: action space does not fit embodiment `{embodiment}`: {why}")]
    Mismatch {
        /// The policy's manifest digest.
        digest: String,
        /// The robot's embodiment.
        embodiment: &'static str,
        /// Why.
        why: String,
    },
    /// The observation does not fit the policy (camera count, image bytes, state).
    #[error("observation: {0}")]
    Observation(String),
    /// The model refused the example or produced a non-finite action.
    #[error("model: {0}")]
    Model(Box<joyra_model::error::ModelError>),
    /// Normalisation failed (an embodiment without statistics).
    #[error("normalisation: {0}")]
    Norm(Box<joyra_model::normalize::NormError>),
    /// The tokenizers refused the observation.
    #[error("tokens: {0}")]
    Tokens(Box<joyra_model::tokens::TokenError>),
}

impl From<joyra_model::error::ModelError> for PolicyError {
    fn from(e: joyra_model::error::ModelError) -> Self {
        PolicyError::Model(Box::new(e))
    }
}

impl From<joyra_model::normalize::NormError> for PolicyError {
    fn from(e: joyra_model::normalize::NormError) -> Self {
        PolicyError::Norm(Box::new(e))
    }
}

impl From<joyra_model::tokens::TokenError> for PolicyError {
    fn from(e: joyra_model::tokens::TokenError) -> Self {
        PolicyError::Tokens(Box::new(e))
    }
}
