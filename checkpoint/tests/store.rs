//! Behaviour of the store: round trip, corruption refused with the file named, latest_valid,
//! retention, signing, policy export, promotions and the CLI. Crash safety is in `crash.rs`,
//! Python interoperability in `python.rs`.

use std::collections::BTreeMap;
use std::path::Path;

use joyra_checkpoint::cli::{self, CkptArgs, CkptCommand, KeysArgs, KeysCommand};
use joyra_checkpoint::policy::{self, PolicyInputs};
use joyra_checkpoint::signing;
use joyra_checkpoint::{
    BestBy, Error, ManifestFields, Retention, Store, TensorRef, Validity, MANIFEST_FILE,
    MODEL_FILE, OPTIM_FILE,
};
use serde_json::json;

fn values(n: usize, seed: f32) -> Vec<f32> {
    (0..n).map(|i| seed + (i as f32) * 0.25 - 3.0).collect()
}

fn fields(step: u64, loss: f64) -> ManifestFields {
    ManifestFields {
        job: "tiny".into(),
        stage: 2,
        step,
        model_config: json!({"d_model": 8, "layers": 1}),
        data_fingerprint: "abc123".into(),
        sampler_state: json!({"cursor": step * 4}),
        rng_state: json!([1, 2, 3]),
        world_size: 2,
        metrics: BTreeMap::from([
            ("loss".to_string(), loss),
            ("success".to_string(), 1.0 - loss),
        ]),
        parent: None,
        training_seeds: vec![[10_000, 10_004]],
    }
}

/// Commits a small checkpoint whose values depend on `seed`.
fn commit(store: &Store, id: &str, step: u64, seed: f32, loss: f64) {
    let w = values(12, seed);
    let b = values(3, seed + 1.0);
    let m1 = values(12, seed * 0.5);
    let model = [
        TensorRef {
            name: "blocks.0.attn.wq",
            shape: &[3, 4],
            data: &w,
        },
        TensorRef {
            name: "blocks.0.attn.bq",
            shape: &[3],
            data: &b,
        },
    ];
    let optim = [TensorRef {
        name: "adamw.m.blocks.0.attn.wq",
        shape: &[3, 4],
        data: &m1,
    }];
    store
        .commit(
            id,
            &model,
            &optim,
            &fields(step, loss),
            &[("norm_stats.json", b"{\"g1\": [0.0, 1.0]}")],
        )
        .expect("commit of a well-formed checkpoint");
}

fn flip_byte(path: &Path, at_from_end: usize) {
    let mut b = std::fs::read(path).expect("read file to corrupt");
    let i = b.len() - 1 - at_from_end;
    b[i] ^= 0x01;
    std::fs::write(path, b).expect("write corrupted file");
}

#[test]
fn round_trip_is_exact_and_zero_copy() {
    let t = tempfile::tempdir().unwrap();
    let store = Store::open(t.path()).unwrap();
    commit(&store, "s2-000010", 10, 1.0, 0.5);
    let l = store.load("s2-000010").unwrap();
    assert_eq!(l.manifest().step, 10);
    assert_eq!(l.manifest().sampler_state, json!({"cursor": 40}));
    let wq = l.model().get("blocks.0.attn.wq").unwrap();
    assert_eq!(wq.shape, &[3, 4]);
    assert_eq!(wq.data, &values(12, 1.0)[..]);
    assert_eq!(
        l.model().names().collect::<Vec<_>>(),
        ["blocks.0.attn.wq", "blocks.0.attn.bq"]
    );
    assert_eq!(
        l.optim().get("adamw.m.blocks.0.attn.wq").unwrap().data,
        &values(12, 0.5)[..]
    );
    assert_eq!(l.extra("norm_stats.json").unwrap(), b"{\"g1\": [0.0, 1.0]}");
    assert!(matches!(
        l.model().get("nope"),
        Err(Error::NoSuchTensor { .. })
    ));
    // Zero copy: the slice points into the mapped file.
    let file_len = std::fs::metadata(l.dir().join(MODEL_FILE)).unwrap().len() as usize;
    assert_eq!(l.model().byte_len(), file_len);
    assert_eq!(store.latest().unwrap().unwrap().as_str(), "s2-000010");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let t = tempfile::tempdir().unwrap();
    let store = Store::open(t.path()).unwrap();
    let w = [1.0f32; 5];
    let wrong_shape = [TensorRef {
        name: "a",
        shape: &[2, 3],
        data: &w,
    }];
    let e = store
        .commit("x1", &wrong_shape, &[], &fields(1, 0.1), &[])
        .unwrap_err();
    assert!(
        e.to_string().contains("\"a\"") && e.to_string().contains("shape"),
        "{e}"
    );
    let dup = [
        TensorRef {
            name: "a",
            shape: &[5],
            data: &w,
        },
        TensorRef {
            name: "a",
            shape: &[5],
            data: &w,
        },
    ];
    assert!(matches!(
        store.commit("x1", &dup, &[], &fields(1, 0.1), &[]),
        Err(Error::BadTensor { .. })
    ));
    assert!(matches!(
        store.commit("../evil", &[], &[], &fields(1, 0.1), &[]),
        Err(Error::InvalidName { .. })
    ));
    assert!(matches!(
        store.commit("LATEST", &[], &[], &fields(1, 0.1), &[]),
        Err(Error::InvalidName { .. })
    ));
    let mut f = fields(1, 0.1);
    f.metrics.insert("loss".into(), f64::NAN);
    assert!(matches!(
        store.commit("x1", &[], &[], &f, &[]),
        Err(Error::BadField { .. })
    ));
    assert!(matches!(
        store.commit("x1", &[], &[], &fields(1, 0.1), &[("manifest.json", b"")]),
        Err(Error::InvalidName { .. })
    ));
    // Nothing half-written is left behind and nothing is listed.
    assert!(store.list().unwrap().is_empty());
    commit(&store, "x1", 1, 0.0, 0.1);
    assert!(matches!(
        store.commit("x1", &[], &[], &fields(1, 0.1), &[]),
        Err(Error::AlreadyExists { .. })
    ));
    assert!(matches!(store.load("missing"), Err(Error::NotFound { .. })));
}

#[test]
fn corruption_is_refused_naming_the_file_and_latest_valid_falls_back() {
    type Corrupt = fn(&Path);
    let cases: [(&str, Corrupt, &str); 6] = [
        (
            "bit flip in model data",
            |d| flip_byte(&d.join(MODEL_FILE), 3),
            "sha256",
        ),
        (
            "bit flip in optim data",
            |d| flip_byte(&d.join(OPTIM_FILE), 0),
            "sha256",
        ),
        (
            "truncated model",
            |d| {
                let p = d.join(MODEL_FILE);
                let len = std::fs::metadata(&p).unwrap().len();
                std::fs::OpenOptions::new()
                    .write(true)
                    .open(&p)
                    .unwrap()
                    .set_len(len - 8)
                    .unwrap();
            },
            "size",
        ),
        (
            "missing optim",
            |d| std::fs::remove_file(d.join(OPTIM_FILE)).unwrap(),
            "missing",
        ),
        (
            "bad manifest",
            |d| std::fs::write(d.join(MANIFEST_FILE), b"{\"format_version\": 1,").unwrap(),
            "bad manifest",
        ),
        (
            "altered extra",
            |d| std::fs::write(d.join("norm_stats.json"), b"{\"g1\": [9.0, 1.0]}").unwrap(),
            "sha256",
        ),
    ];
    for (what, corrupt, expect) in cases {
        let t = tempfile::tempdir().unwrap();
        let store = Store::open(t.path()).unwrap();
        commit(&store, "s2-000001", 1, 1.0, 0.5);
        commit(&store, "s2-000002", 2, 2.0, 0.4);
        corrupt(&store.dir("s2-000002"));
        let err = store.load("s2-000002").expect_err(what).to_string();
        assert!(err.contains(expect), "{what}: {err}");
        assert!(
            err.contains("s2-000002"),
            "{what}: error must name the file: {err}"
        );
        let (id, l) = store
            .latest_valid()
            .unwrap()
            .expect("an older valid checkpoint");
        assert_eq!(id.as_str(), "s2-000001", "{what}");
        assert_eq!(
            l.model().get("blocks.0.attn.wq").unwrap().data,
            &values(12, 1.0)[..]
        );
        let list = store.list().unwrap();
        assert_eq!(list.len(), 2);
        for e in &list {
            match e.id.as_str() {
                "s2-000001" => assert_eq!(e.validity, Validity::Valid, "{what}"),
                _ => assert!(matches!(e.validity, Validity::Invalid(_)), "{what}"),
            }
        }
    }
}

#[test]
fn retention_keeps_last_best_promoted_and_never_the_only_valid() {
    let t = tempfile::tempdir().unwrap();
    let store = Store::open(t.path()).unwrap();
    let losses = [0.9, 0.1, 0.8, 0.7, 0.6, 0.5];
    for (i, loss) in losses.iter().enumerate() {
        commit(
            &store,
            &format!("s2-{:06}", i + 1),
            i as u64 + 1,
            i as f32,
            *loss,
        );
    }
    let l3 = store.load("s2-000003").unwrap();
    store
        .promotions()
        .unwrap()
        .promote("g1-lab", "s2-000003", l3.manifest_sha256(), "gate passed")
        .unwrap();
    let policy = Retention {
        keep_last: 2,
        keep_best: Some(BestBy {
            metric: "loss".into(),
            n: 1,
            higher_is_better: false,
        }),
        protect: Default::default(),
    };
    let deleted: Vec<String> = store
        .apply_retention(&policy)
        .unwrap()
        .iter()
        .map(|i| i.to_string())
        .collect();
    assert_eq!(deleted, ["s2-000001", "s2-000004"]);
    let left: Vec<String> = store
        .list()
        .unwrap()
        .iter()
        .map(|e| e.id.to_string())
        .collect();
    assert_eq!(left, ["s2-000002", "s2-000003", "s2-000005", "s2-000006"]);

    // keep nothing: the LATEST one and the promoted one survive.
    let none = Retention::default();
    store.apply_retention(&none).unwrap();
    let left: Vec<String> = store
        .list()
        .unwrap()
        .iter()
        .map(|e| e.id.to_string())
        .collect();
    assert_eq!(left, ["s2-000003", "s2-000006"]);

    // The only valid one is kept even when LATEST points at a corrupt one.
    let t2 = tempfile::tempdir().unwrap();
    let s2 = Store::open(t2.path()).unwrap();
    commit(&s2, "a1", 1, 0.0, 0.3);
    commit(&s2, "a2", 2, 0.0, 0.3);
    flip_byte(&s2.dir("a2").join(MODEL_FILE), 0);
    assert!(s2.apply_retention(&none).unwrap().is_empty());
    assert!(s2.verify("a1").is_ok());
}

#[test]
fn signed_checkpoints_and_policies_refuse_unsigned_foreign_and_tampered() {
    let t = tempfile::tempdir().unwrap();
    let keys = signing::generate_keypair(&t.path().join("keys")).unwrap();
    let other = signing::generate_keypair(&t.path().join("other")).unwrap();
    let sk = signing::load_signing_key(&keys.secret_path).unwrap();
    let vk = signing::load_verifying_key(&keys.public_path).unwrap();
    let other_vk = signing::load_verifying_key(&other.public_path).unwrap();
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(
        std::fs::metadata(&keys.secret_path)
            .unwrap()
            .permissions()
            .mode()
            & 0o777,
        0o600
    );
    // The secret never shows in Debug output.
    let secret_hex = hex::encode(sk.to_bytes());
    assert!(!format!("{sk:?}").contains(&secret_hex));
    assert!(matches!(
        signing::generate_keypair(&t.path().join("keys")),
        Err(Error::AlreadyExists { .. })
    ));

    let store = Store::open(t.path().join("store")).unwrap();
    commit(&store, "c1", 1, 1.0, 0.2);
    assert!(matches!(
        store.load_signed("c1", &vk),
        Err(Error::Unsigned { .. })
    ));
    let sig = store.sign("c1", &sk).unwrap();
    assert!(!serde_json::to_string(&sig).unwrap().contains(&secret_hex));
    for entry in std::fs::read_dir(store.dir("c1")).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap();
        assert!(!String::from_utf8_lossy(&bytes).contains(&secret_hex));
    }
    store.load_signed("c1", &vk).unwrap();
    assert!(matches!(
        store.load_signed("c1", &other_vk),
        Err(Error::BadSignature { .. })
    ));
    // Tamper with the manifest (a metric) keeping it valid JSON.
    let mpath = store.dir("c1").join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&mpath)
        .unwrap()
        .replace("\"step\": 1,", "\"step\": 7,");
    std::fs::write(&mpath, text).unwrap();
    let err = store.load_signed("c1", &vk).unwrap_err();
    assert!(
        matches!(err, Error::BadSignature { .. }) && err.to_string().contains("manifest altered"),
        "{err}"
    );
    // A loose secret key file is refused.
    std::fs::set_permissions(&keys.secret_path, std::fs::Permissions::from_mode(0o644)).unwrap();
    assert!(matches!(
        signing::load_signing_key(&keys.secret_path),
        Err(Error::BadKey { .. })
    ));

    // Policy export: signed, verifiable, tamper-evident.
    commit(&store, "c2", 2, 2.0, 0.1);
    let l = store.load("c2").unwrap();
    let weights = l.model().tensors().unwrap();
    let (cfg, norm, tok, act) = (
        json!({"d": 8}),
        json!({"g1": {"mean": [0.0]}}),
        json!({"vocab": 3}),
        json!({"dim": 32}),
    );
    let inputs = PolicyInputs {
        source_checkpoint: "c2",
        source_manifest_sha256: l.manifest_sha256(),
        weights: &weights,
        model_config: &cfg,
        norm_stats: &norm,
        tokenizer: &tok,
        action_space: &act,
        run_settings: &serde_json::json!({ "n_action_steps": 8 }),
        training_seeds: &[[10_000, 10_020]],
    };
    let pdir = t.path().join("policy-c2");
    policy::export_policy(&pdir, &inputs, &sk).unwrap();
    let p = policy::load_policy(&pdir, &vk).unwrap();
    assert_eq!(
        p.weights.get("blocks.0.attn.wq").unwrap().data,
        &values(12, 2.0)[..]
    );
    assert_eq!(p.norm_stats, norm);
    assert_eq!(p.run_settings["n_action_steps"], 8);
    assert_eq!(p.manifest.training_seeds, vec![[10_000, 10_020]]);
    assert!(
        p.weights.get("adamw.m.blocks.0.attn.wq").is_err(),
        "no optimiser state in a policy"
    );
    assert!(matches!(
        policy::load_policy(&pdir, &other_vk),
        Err(Error::BadSignature { .. })
    ));
    flip_byte(&pdir.join(policy::WEIGHTS_FILE), 1);
    assert!(matches!(
        policy::load_policy(&pdir, &vk),
        Err(Error::DigestMismatch { .. })
    ));
    std::fs::remove_file(pdir.join(policy::POLICY_SIGNATURE_FILE)).unwrap();
    assert!(matches!(
        policy::load_policy(&pdir, &vk),
        Err(Error::Unsigned { .. })
    ));
}

#[test]
fn promotions_promote_rollback_and_keep_history() {
    let t = tempfile::tempdir().unwrap();
    let p = joyra_checkpoint::Promotions::open(t.path()).unwrap();
    let sha = |c: char| c.to_string().repeat(64);
    assert!(p.current("g1").unwrap().is_none());
    assert!(p.rollback("g1", "x").is_err());
    p.promote("g1", "c1", &sha('a'), "first").unwrap();
    assert!(p.rollback("g1", "x").is_err(), "nothing to roll back to");
    p.promote("g1", "c2", &sha('b'), "better").unwrap();
    p.promote("g1", "c3", &sha('c'), "better again").unwrap();
    assert_eq!(p.current("g1").unwrap().unwrap().checkpoint, "c3");
    let r = p.rollback("g1", "regression").unwrap();
    assert_eq!(
        (r.checkpoint.as_str(), r.previous.as_deref()),
        ("c2", Some("c3"))
    );
    assert_eq!(p.current("g1").unwrap().unwrap().manifest_sha256, sha('b'));
    p.rollback("g1", "again").unwrap();
    assert_eq!(p.current("g1").unwrap().unwrap().checkpoint, "c1");
    assert!(p.promote("g1", "c4", "nothex", "x").is_err());
    let h = p.history("g1").unwrap();
    assert_eq!(h.iter().map(|r| r.seq).collect::<Vec<_>>(), [1, 2, 3, 4, 5]);
    // The pointer file agrees with the history.
    let ptr: joyra_checkpoint::Pointer =
        serde_json::from_slice(&std::fs::read(t.path().join("g1.json")).unwrap()).unwrap();
    assert_eq!(ptr.checkpoint, "c1");
    // A torn final line (crash mid-append) is ignored and repaired on the next append.
    let hist = t.path().join("g1.jsonl");
    let mut bytes = std::fs::read(&hist).unwrap();
    bytes.extend_from_slice(b"{\"seq\": 6, \"tar");
    std::fs::write(&hist, &bytes).unwrap();
    assert_eq!(p.history("g1").unwrap().len(), 5);
    p.promote("g1", "c5", &sha('e'), "after crash").unwrap();
    assert_eq!(p.history("g1").unwrap().len(), 6);
    assert_eq!(p.referenced().unwrap().len(), 4);
    // A corrupt middle line is an error naming the line.
    let text = std::fs::read_to_string(&hist)
        .unwrap()
        .replacen("{\"seq\":2", "{\"seq\":x", 1);
    std::fs::write(&hist, text).unwrap();
    let e = p.history("g1").unwrap_err();
    assert!(matches!(e, Error::BadHistory { line: 2, .. }), "{e}");
}

fn run(store: &Path, command: CkptCommand) -> (Result<(), cli::CliError>, String) {
    let mut out = Vec::new();
    let r = cli::run_ckpt(
        &CkptArgs {
            store: store.to_path_buf(),
            command,
        },
        &mut out,
    );
    (r, String::from_utf8(out).unwrap())
}

#[test]
fn cli_lists_shows_verifies_diffs_signs_and_promotes() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("store");
    let store = Store::open(&root).unwrap();
    commit(&store, "s2-000001", 1, 1.0, 0.5);
    commit(&store, "s2-000002", 2, 1.5, 0.25);
    let (r, out) = run(&root, CkptCommand::List { dir: None });
    r.unwrap();
    assert!(
        out.contains("s2-000001") && out.contains("*s2-000002") && out.contains("loss=0.250000"),
        "{out}"
    );
    let (r, out) = run(
        &root,
        CkptCommand::Show {
            id: "s2-000001".into(),
        },
    );
    r.unwrap();
    assert!(
        out.contains("blocks.0.attn.wq") && out.contains("[3, 4]") && out.contains("step: 1"),
        "{out}"
    );
    let (r, out) = run(
        &root,
        CkptCommand::Diff {
            a: "s2-000001".into(),
            b: "s2-000002".into(),
        },
    );
    r.unwrap();
    // wq differs by exactly 0.5 everywhere; bq too.
    assert!(
        out.contains("step: 1 -> 2") && out.contains("5.000000e-1"),
        "{out}"
    );
    assert!(
        out.contains("metrics.loss: Some(0.5) -> Some(0.25)"),
        "{out}"
    );

    let mut keys_out = Vec::new();
    cli::run_keys(
        &KeysArgs {
            command: KeysCommand::Generate {
                out: t.path().join("k"),
            },
        },
        &mut keys_out,
    )
    .unwrap();
    let keys_text = String::from_utf8(keys_out).unwrap();
    assert!(!keys_text.contains("PRIVATE KEY"), "{keys_text}");
    let secret = t.path().join("k").join(signing::SECRET_KEY_FILE);
    let public = t.path().join("k").join(signing::PUBLIC_KEY_FILE);
    run(
        &root,
        CkptCommand::Sign {
            id: "s2-000002".into(),
            key: secret,
        },
    )
    .0
    .unwrap();
    let (r, out) = run(
        &root,
        CkptCommand::Verify {
            ids: vec!["s2-000002".into()],
            key: Some(public.clone()),
        },
    );
    r.unwrap();
    assert!(out.contains("signature ok"), "{out}");
    let (r, _) = run(
        &root,
        CkptCommand::Verify {
            ids: vec!["s2-000001".into()],
            key: Some(public),
        },
    );
    assert!(r.is_err(), "unsigned must fail with --key");

    run(
        &root,
        CkptCommand::Pin {
            target: "g1".into(),
            id: "s2-000001".into(),
            reason: "r".into(),
        },
    )
    .0
    .unwrap();
    run(
        &root,
        CkptCommand::Pin {
            target: "g1".into(),
            id: "s2-000002".into(),
            reason: "r".into(),
        },
    )
    .0
    .unwrap();
    let (r, out) = run(
        &root,
        CkptCommand::Unpin {
            target: "g1".into(),
            reason: "bad".into(),
        },
    );
    r.unwrap();
    assert!(out.contains("s2-000002 -> s2-000001"), "{out}");
    let (_, out) = run(
        &root,
        CkptCommand::History {
            target: "g1".into(),
        },
    );
    assert_eq!(out.lines().count(), 3, "{out}");

    flip_byte(&store.dir("s2-000001").join(MODEL_FILE), 0);
    let (r, out) = run(
        &root,
        CkptCommand::Verify {
            ids: vec![],
            key: None,
        },
    );
    assert!(
        matches!(
            r,
            Err(cli::CliError::VerifyFailed {
                failed: 1,
                total: 2
            })
        ),
        "{out}"
    );
    assert!(
        out.contains("s2-000001: FAILED") && out.contains("model.safetensors"),
        "{out}"
    );
    // A corrupt checkpoint cannot be promoted.
    let (r, _) = run(
        &root,
        CkptCommand::Pin {
            target: "g1".into(),
            id: "s2-000001".into(),
            reason: "r".into(),
        },
    );
    assert!(r.is_err());
}

/// A checkpoint is named by its path as well as by its id; a job's directory of stage stores
/// lists each store; a store that does not exist is an error, not a new directory.
#[test]
fn cli_takes_paths_lists_stores_of_stores_and_refuses_a_missing_store() {
    let t = tempfile::tempdir().unwrap();
    let job = t.path().join("job-1");
    for (stage, id) in [("stage1", "s1-000001"), ("stage2", "s2-000001")] {
        let store = Store::open(job.join(stage)).unwrap();
        commit(&store, id, 1, 1.0, 0.5);
    }
    let nowhere = t.path().join("nowhere");
    let ckpt = job.join("stage1").join("s1-000001");
    let (r, out) = run(
        &nowhere,
        CkptCommand::Verify {
            ids: vec![ckpt.display().to_string()],
            key: None,
        },
    );
    r.unwrap();
    assert!(out.contains("s1-000001: ok"), "{out}");
    let (r, out) = run(&job, CkptCommand::List { dir: None });
    r.unwrap();
    assert!(
        out.contains("stage1:") && out.contains("stage2:") && out.contains("s2-000001"),
        "{out}"
    );
    assert!(!out.contains("CORRUPT"), "{out}");
    let (r, _) = run(&nowhere, CkptCommand::List { dir: None });
    let e = r.unwrap_err().to_string();
    assert!(e.contains("no such checkpoint store"), "{e}");
    assert!(!nowhere.exists(), "listing must not create the store");
}
