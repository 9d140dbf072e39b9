//! `ModelRunner` end to end on a tiny generated data set (one task, one episode per source,
//! 16-pixel images) with the `tiny` model at W = 1: stages 1 → 2 → 3 with hand-off, the
//! loss going down on fixed data, bit-identical resume from a mid-stage checkpoint, ranks on
//! one host and over zenoh, the statistics of the target source, and the final checkpoint
//! exporting as a policy through deploy's `export_checkpoint`.
//!
//! Fine-tuning, the weight average and the fitted read-outs are in `fine_tune.rs`; collective
//! and train-loop tests live in `collective.rs` and `train.rs`.

mod common;
use common::*;

#[test]
fn three_stages_hand_off_and_export_a_policy() {
    let t = tempfile::tempdir().expect("temp dir");
    let (run_dir, ckpt) = (t.path().join("run"), t.path().join("ckpt"));
    let mut from = None;
    for stage in 1..=3u8 {
        let o = order(plan(stage, 3, 0, &ckpt), &run_dir, from.clone());
        let (r, events) = run(&o, None);
        let last = r.expect("stage runs");
        assert!(
            matches!(events.first(), Some(EventKind::Started { stage: s, start_step: 0 }) if *s == stage)
        );
        let losses = step_losses(&events);
        assert_eq!(losses.len(), 3, "one step event per step");
        assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
        assert!(last.is_dir(), "final checkpoint {} exists", last.display());
        assert!(events
            .iter()
            .any(|e| matches!(e, EventKind::Checkpoint { step: 3, path, .. } if *path == last)));
        if let Some(prev) = &from {
            assert_ne!(
                params(prev),
                params(&last),
                "stage {stage} trained on from its predecessor"
            );
        }
        from = Some(last);
    }
    let last = from.expect("three stages ran");
    // Cached preparation: the statistics and tokenizers were written once and reused.
    for f in ["norm_stats.json", "tokenizers.json", "fingerprint.txt"] {
        assert!(run_dir.join("prepared").join(f).is_file(), "{f}");
    }
    let key_dir = t.path().join("keys");
    let keys = joyra_checkpoint::signing::generate_keypair(&key_dir).expect("keys");
    let sk = joyra_checkpoint::signing::load_signing_key(&keys.secret_path).expect("sk");
    let (digest, own) = joyra_deploy::runtime::policy::export_checkpoint(
        &last,
        &t.path().join("policy"),
        &[Embodiment::G1Gripper, Embodiment::G1Dexterous],
        &sk,
    )
    .expect("export");
    assert!(
        own,
        "the checkpoint carried its own statistics and tokenizer"
    );
    assert_eq!(digest.len(), 64);
}

#[test]
fn stage2_loss_decreases_on_fixed_data() {
    let t = tempfile::tempdir().expect("temp dir");
    let mut p = plan(2, 30, 0, &t.path().join("ckpt"));
    p.lr.peak = 3e-3;
    p.lr.floor = 3e-4;
    let o = order(p, &t.path().join("run"), None);
    let (r, events) = run(&o, None);
    r.expect("stage runs");
    let l = step_losses(&events);
    assert_eq!(l.len(), 30);
    assert!(l.iter().all(|v| v.is_finite()), "{l:?}");
    let first: f64 = l[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = l[25..].iter().sum::<f64>() / 5.0;
    assert!(
        last < 0.9 * first,
        "mean loss of the last 5 steps {last} vs first 5 {first}: {l:?}"
    );
}

#[test]
fn resume_mid_stage_gives_the_same_bits() {
    let t = tempfile::tempdir().expect("temp dir");
    let straight = order(
        plan(2, 8, 4, &t.path().join("ckpt-a")),
        &t.path().join("run-a"),
        None,
    );
    let (r, _) = run(&straight, None);
    let a = r.expect("uninterrupted run");

    let o = order(
        plan(2, 8, 4, &t.path().join("ckpt-b")),
        &t.path().join("run-b"),
        None,
    );
    let (r, events) = run(&o, Some(4));
    assert_eq!(
        r,
        Err(RunError::Stopped),
        "stops after the step-4 checkpoint"
    );
    assert_eq!(step_losses(&events).len(), 4);
    // Resumed with no resume point named: the runner finds its own newest checkpoint.
    let (r, events) = run(&o, None);
    let b = r.expect("resumed run");
    assert!(matches!(
        events.first(),
        Some(EventKind::Started { start_step: 4, .. })
    ));
    assert_eq!(step_losses(&events).len(), 4);
    assert_eq!(
        params(&a),
        params(&b),
        "resumed parameters equal bit for bit"
    );
}

#[test]
fn two_ranks_on_one_host_match_one_rank_bit_for_bit() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 3, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let (r, _) = run(&one, None);
    let single = r.expect("W = 1 run");

    let mut two = order(
        plan(2, 3, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.job = JobId(format!("tiny-w2-{}", std::process::id()));
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: "one-host".into(),
        })
        .collect();
    let handles: Vec<_> = (0..2u32)
        .map(|rank| {
            let mut o = two.clone();
            o.rank = rank;
            std::thread::Builder::new()
                .name(format!("rank-{rank}"))
                .spawn(move || run(&o, None))
                .expect("spawn rank")
        })
        .collect();
    let mut paths = Vec::new();
    for (rank, h) in handles.into_iter().enumerate() {
        let (r, events) = h.join().expect("rank thread");
        paths.push(r.expect("W = 2 run"));
        let steps = step_losses(&events).len();
        assert_eq!(
            steps,
            if rank == 0 { 3 } else { 0 },
            "only rank 0 reports steps"
        );
    }
    assert_eq!(
        paths[0], paths[1],
        "both ranks name rank 0's final checkpoint"
    );
    assert_eq!(
        params(&single),
        params(&paths[0]),
        "W = 2 over iceoryx2 gives W = 1's parameters"
    );
}

#[test]
fn two_ranks_overlapping_small_buckets_match_one_rank_reducing_inline() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 3, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let mut inline = ModelRunner::local();
    inline.overlap = false;
    let (r, _) = run_with(&one, None, inline);
    let single = r.expect("W = 1 inline run");

    let mut two = order(
        plan(2, 3, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.job = JobId(format!("tiny-w2-buckets-{}", std::process::id()));
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: "one-host".into(),
        })
        .collect();
    let handles: Vec<_> = (0..2u32)
        .map(|rank| {
            let mut o = two.clone();
            o.rank = rank;
            std::thread::Builder::new()
                .name(format!("rank-{rank}"))
                .spawn(move || {
                    let mut runner = ModelRunner::local();
                    runner.bucket_len = 1000;
                    run_with(&o, None, runner)
                })
                .expect("spawn rank")
        })
        .collect();
    let mut results = Vec::new();
    for h in handles {
        let (r, events) = h.join().expect("rank thread");
        results.push((r.expect("W = 2 overlapped run"), events));
    }
    let steps: Vec<&joyra_wire::StepMetrics> = results[0]
        .1
        .iter()
        .filter_map(|e| match e {
            EventKind::Step(m) => Some(m),
            _ => None,
        })
        .collect();
    assert_eq!(steps.len(), 3);
    for m in steps {
        assert!(
            (0.0..=1.0).contains(&m.comm_fraction),
            "exposed communication is a fraction of the step: {}",
            m.comm_fraction
        );
        assert_eq!(m.world_size, 2);
    }
    assert_eq!(
        params(&single),
        params(&results[0].0),
        "W = 2 overlapped in 1000-element buckets gives W = 1 inline's parameters"
    );
}

/// A peer session for the two-host test: `listen` or `connect` on loopback, nothing else.
fn session(listen: Option<&str>, connect: Option<&str>) -> zenoh::Session {
    use zenoh::Wait;
    let s = joyra_wire::ZenohSettings {
        listen: listen.map(|e| vec![e.to_string()]).unwrap_or_default(),
        connect: connect.map(|e| vec![e.to_string()]).unwrap_or_default(),
        ..Default::default()
    };
    let cfg = zenoh::Config::from_json5(&s.to_json5()).expect("zenoh config");
    zenoh::open(cfg).wait().expect("open zenoh session")
}

#[test]
fn two_hosts_over_the_agents_zenoh_sessions_match_one_rank() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 2, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let (r, _) = run(&one, None);
    let single = r.expect("W = 1 run");

    let endpoint = format!("tcp/127.0.0.1:{}", 23000 + std::process::id() % 2000);
    let sessions = [
        session(Some(&endpoint), None),
        session(None, Some(&endpoint)),
    ];
    let mut two = order(
        plan(2, 2, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: format!("host-{r}"),
        })
        .collect();
    let keys = joyra_wire::Keys::new(format!("joyra/test-{}", std::process::id()));
    let handles: Vec<_> = sessions
        .into_iter()
        .enumerate()
        .map(|(rank, s)| {
            let mut o = two.clone();
            o.rank = rank as u32;
            let keys = keys.clone();
            std::thread::Builder::new()
                .name(format!("host-rank-{rank}"))
                .spawn(move || {
                    let stop = AtomicBool::new(false);
                    let mut runner = ModelRunner::with_session(s, keys);
                    runner.run_stage(&o, &stop, &mut |_| {})
                })
                .expect("spawn rank")
        })
        .collect();
    let paths: Vec<PathBuf> = handles
        .into_iter()
        .map(|h| h.join().expect("rank thread").expect("W = 2 run"))
        .collect();
    assert_eq!(
        params(&single),
        params(&paths[0]),
        "W = 2 over zenoh gives W = 1's parameters"
    );
}

#[test]
fn statistics_from_the_target_source_are_its_own_and_change_the_fingerprint() {
    use joyra_worker::data::{prepare, prepare_with, DataError};
    let t = tempfile::tempdir().expect("temp dir");
    let cfg = joyra_model::config::ModelConfig::tiny();
    let all: Vec<(String, PathBuf)> = SOURCES
        .iter()
        .map(|(_, n)| (n.to_string(), data_dir().join(n)))
        .collect();
    let names: Vec<String> = all.iter().map(|(n, _)| n.clone()).collect();
    let pooled = prepare(&all, &t.path().join("pooled"), &cfg).expect("pooled");
    let listed = prepare_with(&all, &names, &t.path().join("listed"), &cfg, None).expect("listed");
    assert_eq!(
        pooled.fingerprint, listed.fingerprint,
        "every source listed is the default"
    );
    let sim = prepare_with(&all, &["sim".into()], &t.path().join("sim"), &cfg, None).expect("sim");
    assert_ne!(sim.fingerprint, pooled.fingerprint);
    // The G1 gripper (in sim and real) takes the statistics of a job that reads sim alone.
    let only: Vec<(String, PathBuf)> = vec![("sim".into(), data_dir().join("sim"))];
    let sim_alone = prepare(&only, &t.path().join("alone"), &cfg).expect("sim alone");
    let g1 = Embodiment::G1Gripper;
    assert_eq!(sim.stats.embodiments[&g1], sim_alone.stats.embodiments[&g1]);
    assert_ne!(sim.stats.embodiments[&g1], pooled.stats.embodiments[&g1]);
    match prepare_with(&only, &["real".into()], &t.path().join("bad"), &cfg, None) {
        Err(e @ DataError::StatsSource { .. }) => {
            let m = e.to_string();
            assert!(m.contains("\"real\"") && m.contains("[sim]"), "{m}");
        }
        other => panic!("wrong result {:?}", other.map(|p| p.fingerprint)),
    }
}

/// A source directory made of symbolic links to another's MCAP files (a subset picked by
/// hand, as `data/small_easy` is) is read as those files, not skipped as "no episodes".
#[test]
fn a_source_of_symbolic_links_reads_the_files_they_point_to() {
    use joyra_worker::data::prepare;
    let t = tempfile::tempdir().expect("temp dir");
    let cfg = joyra_model::config::ModelConfig::tiny();
    let linked = t.path().join("linked").join("sim");
    std::fs::create_dir_all(&linked).expect("mkdir");
    let real_dir = data_dir().join("sim");
    let mut n = 0;
    for e in std::fs::read_dir(&real_dir).expect("read sim") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "mcap") {
            std::os::unix::fs::symlink(&p, linked.join(p.file_name().expect("name")))
                .expect("symlink");
            n += 1;
        }
    }
    assert!(n > 0, "the tiny sim source has files");
    let direct = prepare(
        &[("sim".into(), real_dir.clone())],
        &t.path().join("direct"),
        &cfg,
    )
    .expect("direct");
    let via_links = prepare(&[("sim".into(), linked)], &t.path().join("via"), &cfg)
        .expect("a source of links prepares");
    assert_eq!(direct.stats, via_links.stats);
    assert_eq!(direct.fingerprint, via_links.fingerprint);
}
