//! Mutation fuzzing of every decoder that reads bytes from the network or from a file a user
//! hands in: the wire messages (client requests and answers, worker commands, replies and
//! events, the submit ticket), signed robot notices, job specs (TOML), policy manifests and
//! MCAP episode files. Each case takes a valid seed input, applies a few random byte edits
//! (flips, inserts, deletions, truncation, splices of another seed) and decodes it under
//! `catch_unwind`: an error is fine, a panic is a crash, printed with its input (hex).
//!
//! `cargo bench -p joyra-coordinator --bench fuzz_decoders [-- CASES [SEED]]`; CASES defaults
//! to 1 000 000 per in-memory decoder (MCAP, which goes through a file, gets a hundredth).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::Instant;

use joyra_deploy::runtime::notice::SignedNotice;
use joyra_deploy::runtime::robot::PromotionNotice;
use joyra_wire::{decode, ClientRequest, ClientResponse, WorkerCommand, WorkerEvent, WorkerReply};
use rand::{Rng, SeedableRng};

/// The sampler's synthetic episodes (its tests' helper), to write a seed MCAP file.
#[path = "../../sampler/tests/common/mod.rs"]
mod sampler_common;

/// One edit of `b`, drawing from the seeds for splices.
fn mutate(rng: &mut rand_chacha::ChaCha8Rng, b: &mut Vec<u8>, seeds: &[Vec<u8>]) {
    let edits = 1 + rng.gen_range(0..4);
    for _ in 0..edits {
        let len = b.len();
        match rng.gen_range(0..7) {
            0 if len > 0 => {
                let i = rng.gen_range(0..len);
                b[i] ^= 1 << rng.gen_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.gen_range(0..len);
                b[i] = *[
                    b'"', b'{', b'}', b'[', b']', b',', b':', b'\\', b'=', b'\n', 0xff, b'0',
                ]
                .get(rng.gen_range(0..12))
                .unwrap_or(&0);
            }
            2 => {
                let i = rng.gen_range(0..=len);
                b.insert(i, rng.gen());
            }
            3 if len > 0 => {
                let i = rng.gen_range(0..len);
                let n = rng.gen_range(1..=(len - i).min(16));
                b.drain(i..i + n);
            }
            4 if len > 0 => b.truncate(rng.gen_range(0..len)),
            5 if !seeds.is_empty() => {
                let other = &seeds[rng.gen_range(0..seeds.len())];
                if !other.is_empty() {
                    let (i, j) = (rng.gen_range(0..=len), rng.gen_range(0..other.len()));
                    let n = rng.gen_range(1..=(other.len() - j).min(64));
                    b.splice(i..i, other[j..j + n].iter().copied());
                }
            }
            _ if len > 0 => {
                // A large number where a number was.
                let i = rng.gen_range(0..len);
                let digits = b"18446744073709551616";
                b.splice(i..i, digits.iter().copied());
            }
            _ => {}
        }
    }
}

/// Runs `cases` mutated inputs of `seeds` through `decode`; returns (tried, crashes).
fn fuzz(
    name: &str,
    seeds: &[Vec<u8>],
    cases: u64,
    seed: u64,
    decode: &dyn Fn(&[u8]),
) -> (u64, u64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let start = Instant::now();
    let mut crashes = 0;
    for _ in 0..cases {
        let mut b = seeds[rng.gen_range(0..seeds.len())].clone();
        mutate(&mut rng, &mut b, seeds);
        if catch_unwind(AssertUnwindSafe(|| decode(&b))).is_err() {
            crashes += 1;
            if crashes <= 5 {
                eprintln!("{name}: CRASH on {} bytes: {}", b.len(), hex::encode(&b));
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{name:<28} {cases:>9} inputs  {:>9.0} /s  {crashes} crash(es)",
        cases as f64 / secs
    );
    (cases, crashes)
}

fn examples() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let cases: u64 = args
        .first()
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(7);
    // Panics are caught and counted; keep their messages off the terminal.
    std::panic::set_hook(Box::new(|_| {}));
    let mut total = (0u64, 0u64);
    let mut add = |r: (u64, u64)| {
        total.0 += r.0;
        total.1 += r.1;
    };

    let wire_seeds: Vec<Vec<u8>> = [
        r#"{"op":"submit","spec_toml":"name = \"x\"\n[data]\nroot = \"d\"","base_dir":"/a/b"}"#,
        r#"{"op":"status","job":null}"#,
        r#"{"op":"cancel","job":"tiny-1"}"#,
        r#"{"op":"logs","job":"tiny-1","since":3}"#,
        r#"{"reply":"status","jobs":[{"job":"a-1","name":"a","state":"running","stage":1,"step":3,"stage_steps":8,"generation":1,"workers":["w0"],"last_checkpoint":null,"run_dir":"/r","message":"m","submitter":"alice"}]}"#,
        r#"{"worker":"w0","rank":0,"job":"a-1","generation":2,"kind":{"event":"failed","stage":1,"error":"e","retryable":false}}"#,
        r#"{"worker":"w0","rank":0,"job":"a-1","generation":2,"kind":{"event":"checkpoint","stage":1,"step":3,"path":"/c"}}"#,
        r#"{"idempotency_key":"k"}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    add(fuzz(
        "wire: ClientRequest",
        &wire_seeds,
        cases,
        seed,
        &|b| {
            let _ = decode::<ClientRequest>(b);
        },
    ));
    add(fuzz(
        "wire: ClientResponse",
        &wire_seeds,
        cases,
        seed + 1,
        &|b| {
            let _ = decode::<ClientResponse>(b);
        },
    ));
    add(fuzz(
        "wire: WorkerEvent",
        &wire_seeds,
        cases,
        seed + 2,
        &|b| {
            let _ = decode::<WorkerEvent>(b);
        },
    ));
    add(fuzz(
        "wire: WorkerCommand/Reply",
        &wire_seeds,
        cases,
        seed + 3,
        &|b| {
            let _ = decode::<WorkerCommand>(b);
            let _ = decode::<WorkerReply>(b);
            let _ = decode::<joyra_coordinator::client::SubmitTicket>(b);
        },
    ));

    let sk = ed25519_dalek::SigningKey::from_bytes(&[3; 32]);
    let vk = sk.verifying_key();
    let notice_seeds: Vec<Vec<u8>> = [
        PromotionNotice::Rollback,
        PromotionNotice::Promote {
            digest: "ab".repeat(32),
            manifest_bytes: 512,
            path: "/p/q".into(),
        },
        PromotionNotice::PromoteStreamed {
            digest: "cd".repeat(32),
            manifest_bytes: 9,
        },
    ]
    .into_iter()
    .enumerate()
    .map(|(i, n)| {
        serde_json::to_vec(&SignedNotice::sign(&sk, "joyra", "r1", 100 + i as u64, n))
            .expect("encode")
    })
    .collect();
    add(fuzz(
        "robot: SignedNotice::open",
        &notice_seeds,
        cases,
        seed + 4,
        &|b| {
            let _ = SignedNotice::open(b, &vk, "joyra", "r1");
        },
    ));

    let spec_seeds: Vec<Vec<u8>> = ["tiny_local.toml", "small_local.toml", "cluster.toml"]
        .iter()
        .map(|f| std::fs::read(examples().join(f)).expect("an example spec"))
        .collect();
    let base = examples();
    add(fuzz(
        "spec: Job::from_toml",
        &spec_seeds,
        cases,
        seed + 5,
        &|b| {
            let text = String::from_utf8_lossy(b);
            let _ = joyra_coordinator::spec::Job::from_toml(&text, Path::new("<fuzz>"), &base);
        },
    ));

    // A policy manifest, and an MCAP episode file, written here from the project's own code.
    let tmp = tempfile::tempdir().expect("tempdir");
    let policy = tmp.path().join("policy");
    joyra_deploy::runtime::initial_policy(
        &policy,
        "tiny",
        1,
        &[joyra_model::action_space::Embodiment::G1Gripper],
        &sk,
    )
    .expect("a policy");
    let manifest = std::fs::read(policy.join(joyra_checkpoint::policy::POLICY_MANIFEST_FILE))
        .expect("policy.json");
    add(fuzz(
        "policy: PolicyManifest",
        &[manifest],
        cases,
        seed + 6,
        &|b| {
            let _ = serde_json::from_slice::<joyra_checkpoint::policy::PolicyManifest>(b);
        },
    ));

    let file = tmp.path().join("episodes.mcap");
    let mut writer = joyra_sampler::mcap_io::EpisodeWriter::create(&file).expect("writer");
    for id in ["e0", "e1"] {
        let ep = sampler_common::episode(
            id,
            joyra_sampler::episode::Source::Sim,
            joyra_model::action_space::Embodiment::G1Gripper,
            3,
            1,
            8,
            6,
        );
        writer.write_episode(&ep).expect("write episode");
    }
    writer.finish().expect("finish");
    let bytes = std::fs::read(&file).expect("mcap");
    let probe = tmp.path().join("probe.mcap");
    add(fuzz(
        "mcap: EpisodeFile",
        &[bytes],
        cases / 100,
        seed + 7,
        &|b| {
            if std::fs::write(&probe, b).is_ok() {
                if let Ok(f) = joyra_sampler::mcap_io::EpisodeFile::open(&probe) {
                    let _ = f.verify();
                    for e in 0..f.num_episodes().min(2) {
                        let _ = f.read_episode(e);
                    }
                }
            }
        },
    ));
    println!("total: {} inputs, {} crash(es)", total.0, total.1);
    if total.1 > 0 {
        std::process::exit(1);
    }
}
