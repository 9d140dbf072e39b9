//! Seed splits, enforced: a policy's signed manifest carries the seeds it was trained on, and
//! an evaluation refuses to draw any of them (`--split val|test`: any seed of the split;
//! plain seeds: the candidates); results name their split, seeds and training seeds; the
//! tables rendered from results carry the expert's row and Wilson intervals.

use std::path::{Path, PathBuf};

use joyra_checkpoint::signing::{generate_keypair, load_signing_key, load_verifying_key};
use joyra_deploy::eval::{self, tables, EvalError, EvalOptions};
use joyra_deploy::runtime::plain_tokenizers;
use joyra_deploy::runtime::policy::{export_vla, ActionSpaceSpec, ExportParts, RunSettings};
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;
use joyra_model::normalize::{EmbodimentStats, NormStats};
use joyra_sampler::splits::{SeedRanges, Split};

/// A tiny policy trained (as its manifest says) on `seeds`, signed; returns it and the key.
fn policy(root: &Path, name: &str, seeds: &SeedRanges) -> (PathBuf, ed25519_dalek::VerifyingKey) {
    let keys = generate_keypair(&root.join(format!("keys-{name}"))).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("sk");
    let tokenizers = plain_tokenizers(joyra_model::config::ModelConfig::tiny().flow.horizon)
        .expect("tokenizers");
    let cfg = joyra_model::config::ModelConfig::tiny().with_vocab_size(tokenizers.vocab_size());
    let vla = joyra_model::vla::Vla::new(cfg, 5).expect("vla");
    let mut norm = NormStats::new();
    norm.insert(Embodiment::G1Gripper, EmbodimentStats::default());
    let dir = root.join(name);
    export_vla(
        &dir,
        &vla,
        &ExportParts {
            norm: &norm,
            tokenizers: &tokenizers,
            action_space: &ActionSpaceSpec::unified(&[Embodiment::G1Gripper]),
            source_checkpoint: "test",
            source_manifest_sha256: &"0".repeat(64),
            run_settings: &RunSettings::default(),
            training_seeds: seeds,
        },
        &sk,
    )
    .expect("export");
    (dir, load_verifying_key(&keys.public_path).expect("pk"))
}

fn opts(split: Option<Split>, seed: u64) -> EvalOptions {
    let mut o = EvalOptions::new(Setting::Easy, seed);
    o.split = split;
    o.tasks = vec![Task::Mouse];
    o.trials = 1;
    o.max_ticks = Some(8);
    o
}

#[test]
fn an_evaluation_refuses_a_policy_trained_on_its_split_and_names_the_seeds() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // Trained on train seeds and, wrongly, on five test seeds.
    let seeds = SeedRanges::from_seeds((10_000..10_040).chain(7_000..7_005));
    let (dir, key) = policy(tmp.path(), "leaky", &seeds);
    let p = joyra_deploy::runtime::policy::Policy::load(&dir, &key).expect("load");
    assert_eq!(
        p.training_seeds(),
        &seeds,
        "the signed manifest carries them"
    );

    let err = eval::evaluate(&dir, &key, &opts(Some(Split::Test), 0)).expect_err("overlap");
    match &err {
        EvalError::SeedOverlap { overlap, .. } => assert_eq!(overlap, "7000–7004"),
        other => panic!("{other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("7000–7004") && msg.contains("test split"),
        "{msg}"
    );

    // Plain seeds: refused where the candidates reach a training seed, run elsewhere.
    let err = eval::evaluate(&dir, &key, &opts(None, 10_030)).expect_err("overlap");
    assert!(err.to_string().contains("10030"), "{err}");

    // The validation split it never saw runs, and the results say what it drew from.
    let (r, _) = eval::evaluate(&dir, &key, &opts(Some(Split::Val), 3)).expect("val");
    assert_eq!(r.split.as_deref(), Some("val"));
    assert_eq!(r.seed, 3, "val's seeds start at 0");
    assert_eq!(r.training_seeds, seeds);
    assert!(r.tasks[0]
        .trials
        .iter()
        .all(|t| Split::of(t.seed) == Split::Val));
}

#[test]
fn split_seeds_are_counted_from_the_split_and_stay_inside_it() {
    let o = opts(Some(Split::Test), 2);
    assert_eq!(eval::first_seed(&o).expect("first"), 5_002);
    let late = opts(Some(Split::Test), 4_995);
    let err = eval::first_seed(&late).expect_err("past the split");
    assert!(
        err.to_string().contains("past the split's last seed 9999"),
        "{err}"
    );
    let train = opts(Some(Split::Train), 0);
    assert!(eval::first_seed(&train)
        .expect_err("train")
        .to_string()
        .contains("data generation"));
}

#[test]
fn tables_render_from_results_with_the_expert_row_and_wilson_intervals() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (dir, key) = policy(tmp.path(), "fresh", &SeedRanges::new());
    let mut o = opts(Some(Split::Test), 0);
    o.trials = 2;
    o.command = Some("joyra policy eval fresh --split test".into());
    let (r, _) = eval::evaluate(&dir, &key, &o).expect("eval");
    let mut off = o.clone();
    off.flow_off = true;
    let (r_off, _) = eval::evaluate(&dir, &key, &off).expect("flow off");
    assert!(r_off.flow_off);
    let tdir = tmp.path().join("results/fresh");
    std::fs::create_dir_all(&tdir).expect("dir");
    std::fs::write(
        tdir.join("policy.json"),
        serde_json::to_vec(&r).expect("json"),
    )
    .expect("w");
    std::fs::write(
        tdir.join("off.json"),
        serde_json::to_vec(&r_off).expect("json"),
    )
    .expect("w");
    std::fs::write(
        tdir.join("table.toml"),
        "title = \"Fresh\"\n[[rows]]\nlabel = \"policy\"\nresults = \"policy.json\"\n\
         [[rows]]\nlabel = \"flow output zeroed\"\nresults = \"off.json\"\n",
    )
    .expect("w");
    let page = "# Results\n\n<!-- table: fresh -->\nstale\n<!-- end table -->\n\nafter\n";
    let out = tables::render_page(page, &tmp.path().join("results")).expect("render");
    assert!(
        out.starts_with("# Results\n\n<!-- table: fresh -->\n**Fresh**"),
        "{out}"
    );
    assert!(
        out.contains("| scripted expert (every candidate seed) |"),
        "{out}"
    );
    assert!(out.contains("| policy | 0 [0, 66] |"), "{out}");
    assert!(out.contains("| flow output zeroed |"), "{out}");
    assert!(
        out.contains("joyra policy eval fresh --split test"),
        "{out}"
    );
    assert!(out.ends_with("<!-- end table -->\n\nafter\n"), "{out}");
    assert!(!out.contains("stale"));
    // Rendering is a fixed point: the page it wrote renders to itself.
    assert_eq!(
        tables::render_page(&out, &tmp.path().join("results")).expect("again"),
        out
    );
    // A table no marker names is refused.
    let err =
        tables::render_page("# nothing\n", &tmp.path().join("results")).expect_err("unplaced");
    assert!(
        err.to_string().contains("table `fresh` is not on the page"),
        "{err}"
    );
}
