//! The robot runtime: refusals (unsigned, tampered, wrong key, mismatched action space, wrong
//! notice digest) keep the old policy; a verified promotion swaps at a tick boundary without
//! missing a tick; rollback returns to the previous policy; a promotion over zenoh reaches a
//! running robot; every policy the loop runs, a swapped-in one too, runs at the loop's
//! starting-noise scale.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use joyra_checkpoint::signing::{generate_keypair, load_signing_key, load_verifying_key};
use joyra_deploy::runtime::control::{run_episode, ControlOptions, PolicySlot};
use joyra_deploy::runtime::notice::{self, SignedNotice};
use joyra_deploy::runtime::policy::Policy;
use joyra_deploy::runtime::robot::{handle_notice, PromotionNotice, Refusal};
use joyra_deploy::runtime::{initial_policy, robot};
use joyra_deploy::sim::env::{Env, EnvConfig};
use joyra_deploy::sim::render::Renderer;
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;
use sha2::Digest;

const G1: Embodiment = Embodiment::G1Gripper;

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    key: ed25519_dalek::VerifyingKey,
    sk: ed25519_dalek::SigningKey,
    a: PathBuf,
    b: PathBuf,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path().to_path_buf();
    let keys = generate_keypair(&root.join("keys")).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("secret key");
    let key = load_verifying_key(&keys.public_path).expect("public key");
    let a = root.join("policy-a");
    let b = root.join("policy-b");
    initial_policy(&a, "tiny", 1, &[G1], &sk).expect("export a");
    initial_policy(&b, "tiny", 2, &[G1], &sk).expect("export b");
    Fixture {
        _tmp: tmp,
        root,
        key,
        sk,
        a,
        b,
    }
}

fn notice(dir: &Path) -> PromotionNotice {
    let bytes = std::fs::read(dir.join("policy.json")).expect("policy.json");
    PromotionNotice::Promote {
        digest: hex::encode(sha2::Sha256::digest(&bytes)),
        manifest_bytes: bytes.len() as u64,
        path: dir.to_path_buf(),
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), to.join(e.file_name())).expect("copy");
    }
}

fn assert_kept(slot: &PolicySlot, old: &str) {
    assert_eq!(
        slot.at_tick_boundary(),
        None,
        "nothing may be staged after a refusal"
    );
    assert_eq!(slot.active_digest(), old);
}

#[test]
fn refuses_unsigned_tampered_foreign_and_mismatched_and_keeps_the_old_policy() {
    let f = fixture();
    let slot = PolicySlot::new(Policy::load(&f.a, &f.key).expect("load a"));
    let old = slot.active_digest();

    // Unsigned: the signature file is gone.
    let unsigned = f.root.join("unsigned");
    copy_dir(&f.b, &unsigned);
    std::fs::remove_file(unsigned.join("policy.sig.json")).expect("rm sig");
    let err = handle_notice(&slot, &notice(&unsigned), &f.key, G1).expect_err("unsigned");
    assert!(
        err.to_string().contains("unsigned") || err.to_string().contains("sig"),
        "{err}"
    );
    assert_kept(&slot, &old);

    // Tampered: one byte of the weights flipped (the manifest is intact and signed).
    let tampered = f.root.join("tampered");
    copy_dir(&f.b, &tampered);
    let w = tampered.join("weights.safetensors");
    let mut bytes = std::fs::read(&w).expect("weights");
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&w, bytes).expect("write");
    let err = handle_notice(&slot, &notice(&tampered), &f.key, G1).expect_err("tampered");
    assert!(matches!(err, Refusal::Policy(_)), "{err}");
    assert_kept(&slot, &old);

    // Signed by another key.
    let keys2 = generate_keypair(&f.root.join("keys2")).expect("keys2");
    let sk2 = load_signing_key(&keys2.secret_path).expect("sk2");
    let foreign = f.root.join("foreign");
    initial_policy(&foreign, "tiny", 3, &[G1], &sk2).expect("foreign");
    handle_notice(&slot, &notice(&foreign), &f.key, G1).expect_err("foreign key");
    assert_kept(&slot, &old);

    // Mismatched action space: trained for a single-arm robot only.
    let sk = &f.sk;
    let single = f.root.join("single");
    initial_policy(&single, "tiny", 4, &[Embodiment::SingleArmGripper], sk).expect("single");
    let err = handle_notice(&slot, &notice(&single), &f.key, G1).expect_err("mismatch");
    assert!(err.to_string().contains("does not fit"), "{err}");
    assert_kept(&slot, &old);

    // A notice whose digest is not the manifest's.
    let mut n = notice(&f.b);
    if let PromotionNotice::Promote { digest, .. } = &mut n {
        *digest = "0".repeat(64);
    }
    let err = handle_notice(&slot, &n, &f.key, G1).expect_err("digest");
    assert!(matches!(err, Refusal::Digest { .. }), "{err}");
    assert_kept(&slot, &old);

    // The genuine one goes through; rollback returns to A.
    handle_notice(&slot, &notice(&f.b), &f.key, G1).expect("b verifies");
    let new = slot.at_tick_boundary().expect("b staged");
    assert_ne!(new, old);
    assert_eq!(slot.active_digest(), new);
    handle_notice(&slot, &PromotionNotice::Rollback, &f.key, G1).expect("rollback");
    assert_eq!(slot.at_tick_boundary().as_deref(), Some(old.as_str()));
    assert!(!slot.stage_rollback(), "nothing before A");
}

#[test]
fn a_hot_swap_misses_no_tick() {
    let f = fixture();
    let slot = Arc::new(PolicySlot::new(Policy::load(&f.a, &f.key).expect("load a")));
    let a = slot.active_digest();
    let mut cfg = EnvConfig::new(Task::Mouse, Setting::Easy, 3, G1);
    cfg.image_size = 16;
    cfg.wrist_cameras = true;
    let mut env = Env::new(cfg).expect("env");
    let opts = ControlOptions {
        replan_every: 2,
        max_ticks: Some(300),
        noise_seed: 5,
        record: false,
        ensemble: None,
        noise_scale: None,
    };
    let mut seen: Vec<(u64, String)> = Vec::new();
    let mut loader = None;
    let (s2, key, b) = (slot.clone(), f.key, f.b.clone());
    let mut spawn = Some(move || {
        std::thread::Builder::new()
            .name("test-loader".into())
            .spawn(move || handle_notice(&s2, &notice(&b), &key, G1).map_err(|e| e.to_string()))
            .expect("spawn")
    });
    let out = run_episode(&mut env, &slot, &opts, &mut Renderer::new(), &mut |t| {
        seen.push((t.tick, t.digest.clone()));
        if t.tick == 10 {
            if let Some(s) = spawn.take() {
                loader = Some(s());
            }
        }
    })
    .expect("episode");
    loader
        .expect("loader started")
        .join()
        .expect("join")
        .expect("b verified");
    let ticks: Vec<u64> = seen.iter().map(|(t, _)| *t).collect();
    assert_eq!(
        ticks,
        (0..out.ticks).collect::<Vec<_>>(),
        "every tick ran exactly once"
    );
    assert_eq!(out.latencies_us.len() as u64, out.ticks);
    let first_b = seen
        .iter()
        .position(|(_, d)| *d != a)
        .expect("the swap happened within the episode");
    assert!(first_b > 10, "swap only after the load started");
    assert!(
        seen[first_b..].iter().all(|(_, d)| *d == seen[first_b].1),
        "one swap, no flapping"
    );
    assert_eq!(slot.swaps(), 1);
}

#[test]
fn a_promotion_over_zenoh_reaches_a_running_robot() {
    let f = fixture();
    let port = 17000 + (std::process::id() % 2000) as u16;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let opts = robot::RobotOptions {
        name: "g1-test".into(),
        namespace: "joyra/rt-test".into(),
        listen: endpoint.clone(),
        zenoh_config: None,
        policy: f.a.clone(),
        key: f.key,
        embodiment: G1,
        task: Task::Mouse,
        setting: Setting::Easy,
        replan_every: Some(4),
        noise_scale: Some(1.0),
        ensemble: None,
        episodes: Some(1),
        max_ticks: Some(200),
        realtime: true,
        cache_dir: f.root.join("cache"),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let h = std::thread::Builder::new()
        .name("robot".into())
        .spawn(move || robot::run_robot(&opts, stop))
        .expect("spawn robot");
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // A refused one first, then the genuine one.
    let unsigned = f.root.join("unsigned");
    copy_dir(&f.b, &unsigned);
    std::fs::remove_file(unsigned.join("policy.sig.json")).expect("rm sig");
    let ns = "joyra/rt-test";
    let link = robot::RobotLink {
        namespace: ns.into(),
        name: "g1-test".into(),
        connect: endpoint.clone(),
        zenoh_config: None,
        signing_key: f.sk.clone(),
    };
    robot::send_notice(&link, &notice(&unsigned)).expect("send unsigned");
    let session = zenoh::Wait::wait(zenoh::open(
        robot::zenoh_config(None, &[], std::slice::from_ref(&endpoint)).expect("config"),
    ))
    .expect("session");
    std::thread::sleep(std::time::Duration::from_millis(300));
    // B, signed by hand so that its bytes can be replayed.
    let key = robot::promote_key(ns, "g1-test");
    let seq = notice::next_seq();
    let b = serde_json::to_vec(&SignedNotice::sign(&f.sk, ns, "g1-test", seq, notice(&f.b)))
        .expect("encode");
    let put = |bytes: &[u8]| {
        zenoh::Wait::wait(session.put(&key, bytes.to_vec())).expect("put");
        std::thread::sleep(std::time::Duration::from_millis(300));
    };
    put(&b);
    // A replayed promotion, an unsigned rollback, one for another namespace: all refused.
    put(&b);
    put(&serde_json::to_vec(&PromotionNotice::Rollback).expect("encode"));
    put(&serde_json::to_vec(&SignedNotice::sign(
        &f.sk,
        "joyra",
        "g1-test",
        seq + 1,
        PromotionNotice::Rollback,
    ))
    .expect("encode"));
    let st = robot::query_status_on(&session, ns, "g1-test").expect("status");
    let said = st.refusals.join("\n");
    assert!(
        said.contains("sequence number") && said.contains("a replayed or older notice"),
        "{said}"
    );
    assert!(said.contains("not a signed notice"), "{said}");
    assert!(said.contains("namespace \"joyra\""), "{said}");
    // Then policy C streamed in chunks over a queryable (no shared path in the notice).
    let c = f.root.join("policy-c");
    initial_policy(&c, "tiny", 9, &[G1], &f.sk).expect("export c");
    let (_server, c_digest) = robot::PolicyServer::start(&session, &c).expect("serve c");
    let size = std::fs::metadata(c.join("policy.json"))
        .expect("meta")
        .len();
    robot::put_notice(
        &session,
        ns,
        "g1-test",
        &f.sk,
        &PromotionNotice::PromoteStreamed {
            digest: c_digest.clone(),
            manifest_bytes: size,
        },
    )
    .expect("send c");
    let r = h.join().expect("join").expect("robot ran");
    assert_eq!(
        r.swaps, 2,
        "the verified promotions swapped; the unsigned policy, the replay, the unsigned \
         rollback and the foreign notice did not"
    );
    assert_eq!(r.digest, c_digest);
    assert!(f
        .root
        .join("cache")
        .join(&c_digest)
        .join("weights.safetensors")
        .exists());
}

/// Temporal ensembling: tick 1's action is the ACT-weighted mean of plan 0's second action and
/// plan 1's first (weights 1 and exp(-m)); with plans that never overlap it changes nothing;
/// a negative weight is refused.
#[test]
fn temporal_ensembling_averages_overlapping_plans() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let keys = generate_keypair(&tmp.path().join("keys")).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("secret key");
    let key = load_verifying_key(&keys.public_path).expect("public key");
    let p = tmp.path().join("policy");
    initial_policy(&p, "tiny", 3, &[G1], &sk).expect("export");
    let run = |replan_every: usize, ensemble: Option<f64>| {
        let slot = PolicySlot::new(Policy::load(&p, &key).expect("load"));
        let mut cfg = EnvConfig::new(Task::Mouse, Setting::Easy, 1, G1);
        cfg.image_size = 16;
        cfg.wrist_cameras = true;
        let mut env = Env::new(cfg).expect("env");
        let opts = ControlOptions {
            replan_every,
            max_ticks: Some(12),
            noise_seed: 9,
            record: true,
            ensemble,
            noise_scale: None,
        };
        run_episode(&mut env, &slot, &opts, &mut Renderer::new(), &mut |_| {}).map(|o| {
            o.frames
                .into_iter()
                .map(|f| f.action)
                .collect::<Vec<Vec<f32>>>()
        })
    };
    let m = std::f64::consts::LN_2;
    let whole = run(4, None).expect("replan 4"); // the tiny chunk is 4 long: no overlap
    let each = run(1, None).expect("replan 1");
    let ens = run(1, Some(m)).expect("ensembled");
    assert_eq!(ens[0], each[0], "one plan covers tick 0");
    let mut differs = false;
    for (i, e) in ens[1].iter().enumerate() {
        let want = (whole[1][i] + 0.5 * each[1][i]) / 1.5;
        assert!((e - want).abs() < 1e-5, "tick 1, entry {i}: {e} vs {want}");
        differs |= (whole[1][i] - each[1][i]).abs() > 1e-4;
    }
    assert!(
        differs,
        "plans 0 and 1 agree at tick 1: the check shows nothing"
    );
    assert_eq!(run(4, Some(m)).expect("no overlap"), whole);
    assert_eq!(run(1, Some(m)).expect("again"), ens, "deterministic");
    let e = run(1, Some(-1.0)).unwrap_err();
    assert!(e.to_string().contains("ensemble"), "{e}");
}

#[test]
fn every_policy_the_loop_runs_takes_its_noise_scale_a_swapped_in_one_too() {
    let f = fixture();
    let mut cfg = EnvConfig::new(Task::Mouse, Setting::Easy, 2, G1);
    cfg.image_size = 16;
    cfg.wrist_cameras = true;
    let opts = |noise_scale: Option<f32>| ControlOptions {
        replan_every: 2,
        max_ticks: Some(8),
        noise_seed: 4,
        record: true,
        ensemble: None,
        noise_scale,
    };
    let actions = |slot: &PolicySlot, o: &ControlOptions| {
        let mut env = Env::new(cfg.clone()).expect("env");
        run_episode(&mut env, slot, o, &mut Renderer::new(), &mut |_| {})
            .expect("episode")
            .frames
            .into_iter()
            .map(|fr| fr.action)
            .collect::<Vec<Vec<f32>>>()
    };
    let load = |dir: &Path, scale: f32| {
        let mut p = Policy::load(dir, &f.key).expect("load");
        p.set_noise_scale(scale).expect("scale");
        p
    };
    // The loop's setting wins over the policy's: a policy left at 1 and run at 0 acts as one
    // set to 0 by hand (as `joyra policy eval --noise-scale 0` loads it), and not as it would at 1.
    let at_zero = actions(&PolicySlot::new(load(&f.a, 1.0)), &opts(Some(0.0)));
    let by_hand = actions(&PolicySlot::new(load(&f.a, 0.0)), &opts(None));
    let at_one = actions(&PolicySlot::new(load(&f.a, 1.0)), &opts(None));
    assert_eq!(at_zero, by_hand);
    assert_ne!(
        at_zero, at_one,
        "the noise scale changes nothing here: no check"
    );
    // A policy promoted mid-episode comes in at 1 (its own default) and runs at the loop's 0.
    let slot = PolicySlot::new(load(&f.a, 1.0));
    let b = load(&f.b, 1.0);
    assert_eq!(b.noise_scale(), 1.0);
    let mut staged = Some(b);
    let mut env = Env::new(cfg.clone()).expect("env");
    run_episode(
        &mut env,
        &slot,
        &opts(Some(0.0)),
        &mut Renderer::new(),
        &mut |t| {
            if t.tick == 3 {
                if let Some(b) = staged.take() {
                    slot.stage(b);
                }
            }
        },
    )
    .expect("episode with a swap");
    assert_eq!(slot.swaps(), 1);
    let active = slot.active();
    let active = active.lock().expect("lock");
    assert_eq!(
        active.digest(),
        Policy::load(&f.b, &f.key).expect("b").digest()
    );
    assert_eq!(
        active.noise_scale(),
        0.0,
        "the promoted policy runs at the loop's scale"
    );
    drop(active);
    // A scale the model refuses is refused before the first tick.
    let mut env = Env::new(cfg.clone()).expect("env");
    let e = run_episode(
        &mut env,
        &slot,
        &opts(Some(-1.0)),
        &mut Renderer::new(),
        &mut |_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("noise scale"), "{e}");
    assert_eq!(env.tick(), 0);
}
