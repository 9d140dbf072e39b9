//! docs/config.md documents every job-spec key and every `[model] overrides` field, and
//! nothing else: its rows' first cells against the code's field lists.

use std::collections::BTreeSet;
use std::path::Path;

use joyra_coordinator::spec::JobSpec;
use joyra_model::config::ModelConfig;

/// A spec that sets every key the job TOML has (values need only parse).
const EVERY_KEY: &str = r#"
name = "all"
seed = 1
run_dir = "runs/all"
[model]
config = "tiny"
overrides = { backbone.d_model = 32 }
init_from = "ckpt"
refit_keyframes = true
[data]
root = "data"
sources = [{ name = "sim", dir = "sim" }]
stats_from = ["sim"]
[[data.generate]]
source = "sim"
tasks = ["cup"]
episodes = 2
seed = 10000
setting = "easy"
embodiments = ["g1_gripper"]
wrist_cameras = true
size = 16
dart_noise = 0.0
[[stages]]
loss = "nll_flow"
steps = 2
global_batch = 8
micro_batches = 2
alpha = 0.5
weight_decay = 0.01
clip_grad_norm = 1.0
ema_decay = 0.9
lr = { peak = 1e-3, warmup_steps = 1, floor = 1e-4 }
early_frames = { ticks = 4, fraction = 0.5 }
[stages.mixture]
weights = { sim = 1.0 }
schedules = { sim = [[0, 1.0], [1, 1.0]] }
[checkpoint]
dir = "ckpt"
every_steps = 1
keep_last = 2
keep_best = 1
best_metric = "loss"
[evaluation]
tasks = ["cup"]
trials = 1
setting = "easy"
seed = 100
[policy]
n_action_steps = 8
noise_scale = 0.0
gripper_gate = true
[promotion]
min_success = 0.5
beat_promoted_by = 0.0
[workers]
count = 1
min_count = 1
hosts = ["a"]
collective_deadline_ms = 1000
step_timeout_ms = 1000
max_restarts = 1
priority = 1
queue_timeout_ms = 1000
"#;

/// Tables whose keys are the user's (source names, model fields): documented by their own rows.
const USER_KEYED: [&str; 3] = [
    "model.overrides",
    "stages.mixture.weights",
    "stages.mixture.schedules",
];

fn documented() -> BTreeSet<String> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/config.md");
    let text = std::fs::read_to_string(&path).expect("docs/config.md");
    text.lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_string)
        .collect()
}

fn collect(prefix: &str, v: &serde_json::Value, out: &mut BTreeSet<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, child) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                out.insert(key.clone());
                if !USER_KEYED.contains(&key.as_str()) {
                    collect(&key, child, out);
                }
            }
        }
        serde_json::Value::Array(items) => {
            for item in items {
                collect(prefix, item, out);
            }
        }
        _ => {}
    }
}

#[test]
fn every_job_key_is_documented_and_every_documented_key_exists() {
    let spec: JobSpec = toml::from_str(EVERY_KEY).expect("the every-key spec parses");
    let mut code = BTreeSet::new();
    collect("", &serde_json::to_value(&spec).expect("json"), &mut code);
    // Keys the spec parses only to refuse by name (never serialised); documented as refused.
    code.insert("zenoh".to_string());
    let docs: BTreeSet<String> = documented()
        .into_iter()
        .filter(|k| !k.starts_with("model.overrides."))
        .collect();
    let undocumented: Vec<_> = code.difference(&docs).collect();
    let stale: Vec<_> = docs.difference(&code).collect();
    assert!(
        undocumented.is_empty(),
        "keys missing from docs/config.md: {undocumented:?}"
    );
    assert!(
        stale.is_empty(),
        "docs/config.md names keys the spec does not have: {stale:?}"
    );
}

#[test]
fn every_model_field_is_documented_and_nothing_else() {
    let code: BTreeSet<String> = ModelConfig::field_names().into_iter().collect();
    let docs: BTreeSet<String> = documented()
        .into_iter()
        .filter_map(|k| k.strip_prefix("model.overrides.").map(str::to_string))
        .collect();
    let undocumented: Vec<_> = code.difference(&docs).collect();
    let stale: Vec<_> = docs.difference(&code).collect();
    assert!(
        undocumented.is_empty(),
        "model fields missing from docs/config.md: {undocumented:?}"
    );
    assert!(
        stale.is_empty(),
        "docs/config.md names model fields that do not exist: {stale:?}"
    );
}
