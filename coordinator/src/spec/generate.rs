//! `[[data.generate]]`: the data a job makes for itself before its first stage, so that one
//! job file runs from nothing (`joyra train --local JOB.toml`). Each entry is one
//! `joyra data generate` run into a source's directory; `crate::datagen` runs it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use joyra_deploy::cli::{generate_options, GenerateArgs};
use joyra_deploy::datagen::GenerateOptions;
use joyra_sampler::splits::Split;

/// `[[data.generate]]`: one generation run, with `joyra data generate`'s options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateSpec {
    /// The source to generate (one of `data.sources`' names); the files go to its directory.
    pub source: String,
    /// Task names; empty: all six.
    #[serde(default)]
    pub tasks: Vec<String>,
    /// Episodes per task and setting.
    pub episodes: usize,
    /// The first scene seed (episode i uses seed + i); every seed must lie in the train split.
    pub seed: u64,
    /// `easy`, `hard` or `both`.
    #[serde(default = "default_setting")]
    pub setting: String,
    /// The sim source's embodiments; empty: all three.
    #[serde(default)]
    pub embodiments: Vec<String>,
    /// Render the wrist cameras too (sim and real).
    #[serde(default)]
    pub wrist_cameras: bool,
    /// Image side in pixels.
    #[serde(default = "default_size")]
    pub size: u32,
    /// DART noise of the sim expert, metres (0: clean demonstrations).
    #[serde(default)]
    pub dart_noise: f64,
}

fn default_setting() -> String {
    "easy".into()
}

fn default_size() -> u32 {
    64
}

impl GenerateSpec {
    /// The generation options for output directory `out`, validated as `joyra data generate`
    /// validates its flags, and the seeds checked against the train split.
    pub fn options(&self, out: &Path) -> Result<GenerateOptions, String> {
        let args = GenerateArgs {
            source: self.source.clone(),
            tasks: if self.tasks.is_empty() {
                "all".into()
            } else {
                self.tasks.join(",")
            },
            episodes: self.episodes,
            seed: self.seed,
            out: out.to_path_buf(),
            setting: self.setting.clone(),
            size: self.size,
            wrist_cameras: self.wrist_cameras,
            embodiments: if self.embodiments.is_empty() {
                "all".into()
            } else {
                self.embodiments.join(",")
            },
            dart_noise: self.dart_noise,
            quiet: false,
        };
        let opts = generate_options(&args).map_err(|e| e.to_string())?;
        let last = self.seed.saturating_add(self.episodes.max(1) as u64 - 1);
        if Split::of(self.seed) != Split::Train || Split::of(last) != Split::Train {
            return Err(format!(
                "seeds {}–{last} are not all in the train split (seeds ≥ {}): val and test \
                 scenes are for evaluation",
                self.seed,
                Split::Train.first()
            ));
        }
        Ok(opts)
    }

    /// The marker file under `out` that says this entry finished.
    pub fn marker(&self, out: &Path) -> PathBuf {
        let json = serde_json::to_vec(self).unwrap_or_default();
        let digest = Sha256::digest(&json);
        let hex: String = digest[..8].iter().map(|b| format!("{b:02x}")).collect();
        out.join(format!(".joyra-generated-{hex}.json"))
    }
}
