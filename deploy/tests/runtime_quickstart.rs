//! The tiny quickstart end to end on the robot side: data of all four sources, the job spec
//! handed to a training callback (here: a stage-3 model checkpoint committed through the
//! checkpoint crate, as the worker's rank 0 commits it), the policy exported from it,
//! evaluated, promoted and swapped into a robot runtime over zenoh. The coordinator's test
//! runs the same with its local mode as the callback.

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use joyra_deploy::quickstart::{self, QuickstartOptions};
use joyra_model::config::ModelConfig;
use joyra_model::vla::Vla;
use joyra_sampler::splits::Split;

#[test]
fn the_tiny_quickstart_runs_end_to_end() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let port = 19000 + (std::process::id() % 2000) as u16;
    let opts = QuickstartOptions {
        out_dir: tmp.path().join("qs"),
        tiny: true,
        seed: 3,
        robot_endpoint: format!("tcp/127.0.0.1:{port}"),
    };
    let mut spec_seen = None;
    let mut train = |spec: &std::path::Path| -> Result<Option<std::path::PathBuf>, String> {
        let text = std::fs::read_to_string(spec).map_err(|e| e.to_string())?;
        spec_seen = Some(text);
        let tokenizers = joyra_deploy::runtime::plain_tokenizers(ModelConfig::tiny().flow.horizon)
            .map_err(|e| e.to_string())?;
        let cfg = ModelConfig::tiny().with_vocab_size(tokenizers.vocab_size());
        let vla = Vla::new(cfg.clone(), 42).map_err(|e| e.to_string())?;
        let model = TensorRef::all(vla.params().iter());
        let store = Store::open(tmp.path().join("ckpt")).map_err(|e| e.to_string())?;
        let fields = ManifestFields {
            job: "qs".into(),
            stage: 3,
            step: 4,
            model_config: serde_json::to_value(&cfg).map_err(|e| e.to_string())?,
            ..Default::default()
        };
        let id = store
            .commit("s3-000004", &model, &[], &fields, &[])
            .map_err(|e| e.to_string())?;
        Ok(Some(store.dir(id.as_str())))
    };
    let s = quickstart::run(&opts, &mut train).expect("quickstart");
    let spec = spec_seen.expect("training was called");
    assert!(
        spec.contains("loss = \"nll\"")
            && spec.contains("loss = \"nll_flow\"")
            && spec.contains("loss = \"flow\"")
    );
    assert_eq!(s.episodes.len(), 4, "all four sources");
    assert!(s.episodes.iter().all(|(_, n)| *n > 0), "{:?}", s.episodes);
    assert!(s.trained, "{}", s.note);
    for p in &s.report {
        assert!(p.exists(), "{}", p.display());
    }
    // An untrained model against the untrained baseline on the validation seeds: the gate
    // refuses it (it must beat the untrained policy), and the robot keeps the baseline.
    assert!(!s.promoted, "{}", s.gate_reason);
    assert!(s.gate_reason.contains("untrained"), "{}", s.gate_reason);
    assert_eq!(s.robot_swaps, 0, "nothing promoted, nothing swapped");
    // The splits: data from train seeds, the gate on val, the report on test.
    let index = joyra_sampler::DatasetIndex::build(s.data_dir.join("sim"), false).expect("index");
    let trained_on = index.seeds();
    assert!(!trained_on.is_empty());
    assert!(trained_on
        .ranges()
        .all(|r| Split::of(r.start) == Split::Train && Split::of(r.end - 1) == Split::Train));
    let results: joyra_deploy::eval::EvalResults =
        serde_json::from_slice(&std::fs::read(&s.report[0]).expect("results")).expect("json");
    assert_eq!(results.split.as_deref(), Some("test"));
    for t in &results.tasks {
        for trial in &t.trials {
            assert_eq!(Split::of(trial.seed), Split::Test, "{}", trial.seed);
            assert!(!trained_on.contains(trial.seed));
        }
    }
    let policy = joyra_deploy::runtime::policy::Policy::load(
        &s.policy_dir,
        &joyra_checkpoint::signing::load_verifying_key(
            &opts.out_dir.join("keys/joyra-signing.pub"),
        )
        .expect("key"),
    )
    .expect("policy");
    assert_ne!(
        s.robot_digest,
        policy.digest(),
        "the robot runs the baseline"
    );
    assert_eq!(policy.source_checkpoint(), "s3-000004");
}
