//! Runs a job's `[[data.generate]]` entries ([`crate::spec::GenerateSpec`]) before its first
//! stage. Each runs once: a marker file named by the entry's digest records that it finished,
//! so a rerun (or a resumed job) skips it; an entry interrupted half-way left no marker and is
//! generated again in full. Two jobs that share a data directory (run side by side) take
//! turns on it: an exclusive lock on `<dir>/.joyra-generate.lock` (released by the OS if a
//! process dies) is held while an entry's marker is checked and its data generated.

use std::path::PathBuf;

use joyra_deploy::datagen::generate;

use crate::spec::Job;

/// What one entry did.
#[derive(Debug, Clone, PartialEq)]
pub struct Generated {
    /// The source's directory.
    pub dir: PathBuf,
    /// The source.
    pub source: String,
    /// Episodes written (0 when skipped).
    pub episodes: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Whether the entry had already run (its marker was there).
    pub skipped: bool,
}

/// Runs every `[[data.generate]]` entry of `job` that has not run yet, in order.
pub fn ensure_data(job: &Job) -> Result<Vec<Generated>, String> {
    let mut out = Vec::new();
    for (i, g) in job.spec.data.generate.iter().enumerate() {
        let plan = job.stages.first().and_then(|s| {
            s.sources
                .iter()
                .find(|p| p.name == g.source)
                .map(|p| p.dir.clone())
        });
        let Some(dir) = plan else {
            return Err(format!(
                "data.generate[{i}].source: {:?} is not in data.sources",
                g.source
            ));
        };
        std::fs::create_dir_all(&dir)
            .map_err(|e| format!("data.generate[{i}]: cannot create {}: {e}", dir.display()))?;
        let lock_path = dir.join(".joyra-generate.lock");
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .and_then(|f| f.lock().map(|()| f))
            .map_err(|e| {
                format!(
                    "data.generate[{i}]: cannot lock {}: {e}",
                    lock_path.display()
                )
            })?;
        let marker = g.marker(&dir);
        if marker.exists() {
            out.push(Generated {
                dir,
                source: g.source.clone(),
                episodes: 0,
                seconds: 0.0,
                skipped: true,
            });
            continue;
        }
        let opts = g
            .options(&dir)
            .map_err(|e| format!("data.generate[{i}]: {e}"))?;
        let report = generate(&opts).map_err(|e| format!("data.generate[{i}]: {e}"))?;
        let record = serde_json::json!({
            "entry": g,
            "episodes": report.episodes,
            "frames": report.frames,
            "seconds": report.seconds,
        });
        let tmp = marker.with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&record).unwrap_or_default())
            .and_then(|()| std::fs::rename(&tmp, &marker))
            .map_err(|e| format!("data.generate[{i}]: cannot write {}: {e}", marker.display()))?;
        out.push(Generated {
            dir,
            source: g.source.clone(),
            episodes: report.episodes,
            seconds: report.seconds,
            skipped: false,
        });
        drop(lock);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn job(dir: &Path, generate: &str) -> Result<Job, crate::spec::SpecError> {
        let text = format!(
            r#"
name = "gen"
run_dir = "run"
[model]
config = "tiny"
[data]
root = "data"
sources = [{{ name = "sim" }}]
{generate}
[[stages]]
loss = "flow"
steps = 1
global_batch = 2
lr = {{ peak = 1e-3, warmup_steps = 0, floor = 1e-4 }}
mixture = {{ weights = {{ sim = 1.0 }} }}
"#
        );
        Job::from_toml(&text, &dir.join("job.toml"), dir)
    }

    const ONE: &str = r#"[[data.generate]]
source = "sim"
tasks = ["mouse"]
episodes = 1
seed = 10000
embodiments = ["g1_gripper"]
size = 16"#;

    #[test]
    fn an_entry_generates_once_and_a_rerun_skips_it() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let job = job(tmp.path(), ONE).expect("valid spec");
        let first = ensure_data(&job).expect("generates");
        assert_eq!(first.len(), 1);
        assert!(!first[0].skipped);
        assert_eq!(first[0].episodes, 1);
        let dir = tmp.path().join("data/sim");
        assert!(std::fs::read_dir(&dir)
            .expect("source dir")
            .filter_map(Result::ok)
            .any(|e| e.file_name().to_string_lossy().ends_with(".mcap")));
        let again = ensure_data(&job).expect("skips");
        assert!(again[0].skipped);
        // The marker is no MCAP file: the index still reads the directory.
        let index = joyra_sampler::index::DatasetIndex::build(&dir, false).expect("index");
        assert_eq!(index.seeds().pairs(), vec![[10000, 10001]]);
    }

    #[test]
    fn seeds_outside_the_train_split_and_unknown_sources_are_refused_by_key() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let val = ONE.replace("seed = 10000", "seed = 100");
        let e = job(tmp.path(), &val).expect_err("val seeds refused");
        let msg = e.to_string();
        assert!(
            msg.contains("data.generate[0]") && msg.contains("train split"),
            "{msg}"
        );
        let web = ONE.replace("source = \"sim\"", "source = \"web\"");
        let e = job(tmp.path(), &web).expect_err("not a listed source");
        assert!(e.to_string().contains("data.generate[0].source"), "{e}");
        let typo = ONE.replace("episodes", "episode");
        assert!(job(tmp.path(), &typo).is_err());
    }
}
