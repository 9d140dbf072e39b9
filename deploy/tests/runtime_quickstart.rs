//! The tiny quickstart end to end on the robot side: data of all four sources, the job spec
//! handed to a training callback (here: a stage-3 model checkpoint committed through the
//! checkpoint crate, as the worker's rank 0 commits it), the policy exported from it,
//! evaluated, promoted and swapped into a robot runtime over zenoh. The coordinator's test
//! runs the same with its local mode as the callback.

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use joyra_deploy::quickstart::{self, QuickstartOptions};
use joyra_model::config::ModelConfig;
use joyra_model::vla::Vla;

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
    assert!(s.promoted);
    assert_eq!(s.robot_swaps, 1, "the robot swapped to the promoted policy");
    let policy = joyra_deploy::runtime::policy::Policy::load(
        &s.policy_dir,
        &joyra_checkpoint::signing::load_verifying_key(
            &opts.out_dir.join("keys/joyra-signing.pub"),
        )
        .expect("key"),
    )
    .expect("policy");
    assert_eq!(s.robot_digest, policy.digest());
    assert_eq!(policy.source_checkpoint(), "s3-000004");
}
