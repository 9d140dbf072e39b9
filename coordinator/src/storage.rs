//! The coordinator's storage root: every path a submitted job names (its run directory, data,
//! checkpoints, the checkpoint it starts from) must resolve inside it, so a
//! client cannot make the coordinator or its workers read or write anywhere else.
//!
//! The check is lexical (after `.` and `..` are resolved) and then physical: the deepest
//! existing ancestor of each path is canonicalised, so a symlink inside the root that points
//! out of it is refused too.

use std::path::{Component, Path, PathBuf};

use crate::spec::Job;

/// `p` with `.` removed and `..` applied lexically; `None` when `..` climbs above the start.
fn lexical(p: &Path) -> Option<PathBuf> {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    return None;
                }
            }
            other => out.push(other.as_os_str()),
        }
    }
    Some(out)
}

/// The canonical form of `p`'s deepest existing ancestor, joined with the rest of `p`.
fn physical(p: &Path) -> PathBuf {
    let mut existing = p.to_path_buf();
    let mut rest = Vec::new();
    loop {
        if let Ok(c) = existing.canonicalize() {
            let mut out = c;
            for r in rest.iter().rev() {
                out.push(r);
            }
            return out;
        }
        match (
            existing.file_name().map(|n| n.to_os_string()),
            existing.parent(),
        ) {
            (Some(name), Some(parent)) => {
                rest.push(name);
                existing = parent.to_path_buf();
            }
            _ => return p.to_path_buf(),
        }
    }
}

/// A storage root: the one directory jobs may name paths inside.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StorageRoot {
    root: PathBuf,
}

impl StorageRoot {
    /// The root at `dir` (made absolute against the current directory and canonicalised).
    pub fn new(dir: &Path) -> std::io::Result<StorageRoot> {
        std::fs::create_dir_all(dir)?;
        Ok(StorageRoot {
            root: dir.canonicalize()?,
        })
    }

    /// The root's path.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// A submission's base directory: a relative one is taken inside the root, an absolute
    /// one as it is (it only anchors relative paths; the paths themselves are checked).
    pub fn base_dir(&self, base_dir: &Path) -> Result<PathBuf, String> {
        let joined = self.root.join(base_dir);
        lexical(&joined).ok_or_else(|| self.outside("base_dir", base_dir))
    }

    /// Refuses `path` (spec key `key`, resolved from `written`) unless it lies inside the
    /// root.
    pub fn check_written(&self, key: &str, written: &Path, path: &Path) -> Result<(), String> {
        let Some(clean) = lexical(&self.root.join(path)) else {
            return Err(self.outside(key, written));
        };
        if !clean.starts_with(&self.root) || !physical(&clean).starts_with(&self.root) {
            return Err(self.outside(key, written));
        }
        Ok(())
    }

    /// Refuses `path` (the value of spec key `key`) unless it resolves inside the root.
    pub fn check(&self, key: &str, path: &Path) -> Result<(), String> {
        self.check_written(key, path, path)
    }

    fn outside(&self, key: &str, path: &Path) -> String {
        format!(
            "{key} = {:?} resolves outside the coordinator's storage root {}: refused \
             (a job's paths must stay inside it; name them relative to the spec)",
            path.display().to_string(),
            self.root.display()
        )
    }

    /// Checks every path of a validated job; the error names the spec key of the first
    /// path outside the root.
    pub fn confine(&self, job: &Job) -> Result<(), String> {
        let spec = &job.spec;
        let raw = |p: &Path| job.base_dir.join(p);
        self.check_written("run_dir", &spec.run_dir, &raw(&spec.run_dir))?;
        self.check_written("data.root", &spec.data.root, &raw(&spec.data.root))?;
        let data_root = raw(&spec.data.root);
        for (i, s) in spec.data.sources.iter().enumerate() {
            if let Some(d) = &s.dir {
                self.check_written(&format!("data.sources[{i}].dir"), d, &data_root.join(d))?;
            }
        }
        if let Some(p) = &spec.model.init_from {
            self.check_written("model.init_from", p, &raw(p))?;
        }
        if let Some(d) = &spec.checkpoint.dir {
            self.check_written("checkpoint.dir", d, &raw(d))?;
        }
        // The plans the workers get, whatever key they came from.
        for (i, st) in job.stages.iter().enumerate() {
            self.check(&format!("stages[{i}].checkpoint.dir"), &st.checkpoint.dir)?;
            for (j, s) in st.sources.iter().enumerate() {
                self.check(&format!("stages[{i}].sources[{j}].dir"), &s.dir)?;
            }
            if let Some(p) = &st.model.init_from {
                self.check("model.init_from", p)?;
            }
        }
        self.check("run_dir", &job.run_dir)
    }
}

/// Validates submitted spec text: with a root, its base directory is taken inside the root
/// and every path it names must stay there; without one (local mode), as written.
pub fn validate(
    root: Option<&StorageRoot>,
    spec_toml: &str,
    base_dir: &Path,
) -> Result<Job, String> {
    let base = match root {
        Some(r) => r.base_dir(base_dir)?,
        None => base_dir.to_path_buf(),
    };
    let job =
        Job::from_toml(spec_toml, Path::new("<submitted>"), &base).map_err(|e| e.to_string())?;
    if let Some(r) = root {
        r.confine(&job)?;
    }
    Ok(job)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(run_dir: &str, extra: &str) -> String {
        format!(
            "name = \"t\"\nrun_dir = \"{run_dir}\"\n[model]\nconfig = \"tiny\"\n{extra}\
             [data]\nroot = \"data\"\nsources = [{{ name = \"sim\" }}]\n\
             [[stages]]\nsteps = 2\nglobal_batch = 2\nmicro_batches = 1\n\
             lr = {{ peak = 0.01, warmup_steps = 1 }}\nmixture = {{ weights = {{ sim = 1.0 }} }}\n"
        )
    }

    fn job(root: &StorageRoot, text: &str, base: &Path) -> Result<(), String> {
        validate(Some(root), text, base).map(|_| ())
    }

    #[test]
    fn paths_inside_pass_and_escapes_are_refused_naming_the_key() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let root = StorageRoot::new(&tmp.path().join("root")).expect("root");
        job(&root, &spec("runs/t", ""), Path::new("jobs")).expect("inside");
        let why = job(&root, &spec("../../etc/x", ""), Path::new("jobs")).unwrap_err();
        assert!(
            why.starts_with("run_dir = \"../../etc/x\" resolves outside"),
            "{why}"
        );
        let why = job(&root, &spec("/etc/x", ""), Path::new("jobs")).unwrap_err();
        assert!(why.starts_with("run_dir = \"/etc/x\""), "{why}");
        let why = job(
            &root,
            &spec("r", "init_from = \"/tmp/ck\"\n"),
            Path::new(""),
        )
        .unwrap_err();
        assert!(why.starts_with("model.init_from"), "{why}");
        let why = job(&root, &spec("r", ""), Path::new("/")).unwrap_err();
        assert!(why.starts_with("run_dir = \"r\""), "{why}");
        let why = job(&root, &spec("r", ""), Path::new("../..")).unwrap_err();
        assert!(why.starts_with("run_dir = \"r\""), "{why}");
        // An absolute spec elsewhere whose paths are all inside the root is fine.
        let inside = root.path().join("runs/t");
        let text = spec(inside.to_str().expect("utf-8"), "").replace(
            "root = \"data\"",
            &format!("root = {:?}", root.path().join("d")),
        );
        job(&root, &text, Path::new("/etc/joyra")).expect("absolute paths inside");
    }

    #[test]
    fn a_symlink_out_of_the_root_is_refused() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let root = StorageRoot::new(&tmp.path().join("root")).expect("root");
        std::fs::create_dir_all(tmp.path().join("outside")).expect("mkdir");
        std::os::unix::fs::symlink(tmp.path().join("outside"), root.path().join("link"))
            .expect("symlink");
        let why = job(&root, &spec("link/run", ""), Path::new("")).unwrap_err();
        assert!(why.starts_with("run_dir = \"link/run\""), "{why}");
    }
}
