//! DAgger's recovery demonstrations (`joyra_deploy::dagger`): the expert takes over exactly
//! where an evaluation trial of the same policy and seed had the world, every episode written
//! is one the expert finished from there, the files do not depend on the worker count, and
//! bad options are refused.

use std::path::PathBuf;

use joyra_checkpoint::signing::{generate_keypair, load_signing_key, load_verifying_key};
use joyra_deploy::dagger::{self, takeover_ticks, DaggerError, DaggerOptions};
use joyra_deploy::eval::{self, report, EvalOptions};
use joyra_deploy::runtime::initial_policy;
use joyra_deploy::sim::env::{Env, EnvConfig};
use joyra_deploy::sim::expert::{self, ExpertOptions};
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;
use joyra_sampler::mcap_io::EpisodeFile;

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    key: ed25519_dalek::VerifyingKey,
    policy: PathBuf,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path().to_path_buf();
    let keys = generate_keypair(&root.join("keys")).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("sk");
    let policy = root.join("policy");
    initial_policy(&policy, "tiny", 7, &[Embodiment::G1Gripper], &sk).expect("export");
    Fixture {
        key: load_verifying_key(&keys.public_path).expect("pk"),
        _tmp: tmp,
        root,
        policy,
    }
}

fn opts(out: PathBuf, jobs: usize) -> DaggerOptions {
    let mut o = DaggerOptions::new(Setting::Easy, out);
    o.tasks = vec![Task::Mouse];
    o.rollouts = 2;
    // The evaluation seeds, so that an evaluation trial can show where the policy was.
    o.seed = 0;
    o.takeovers = 2;
    // Mouse's budget is 600 ticks: takeovers in ticks 1..=60.
    o.takeover_until = 0.1;
    o.noise_scale = Some(0.0);
    o.jobs = jobs;
    o
}

#[test]
fn the_expert_takes_over_where_the_policy_left_the_world() {
    let f = fixture();
    let o = opts(f.root.join("one"), 1);
    let r = dagger::collect(&f.policy, &f.key, &o).expect("collect");
    assert_eq!(r.rollouts, 2);
    assert_eq!(
        r.episodes + r.expert_failed + r.skipped_holding + r.after_end,
        4,
        "every takeover is accounted for: {r:?}"
    );
    assert!(r.episodes > 0, "{r:?}");
    let path = dagger::file_path(
        &o.out_dir,
        Task::Mouse,
        Setting::Easy,
        Embodiment::G1Gripper,
    );
    assert_eq!(r.files, vec![path.clone()]);
    let file = EpisodeFile::open(&path).expect("the file opens");
    let episodes = file.read_all().expect("read");
    assert_eq!(episodes.len(), r.episodes);
    assert_eq!(
        episodes.iter().map(|e| e.frames.len()).sum::<usize>(),
        r.frames
    );

    // Where the policy had the world: an evaluation trial of the same seeds (base seed 0),
    // recorded for the first 61 ticks.
    let mut eo = EvalOptions::new(Setting::Easy, 0);
    eo.tasks = vec![Task::Mouse];
    eo.trials = 2;
    eo.max_ticks = Some(61);
    eo.noise_scale = Some(0.0);
    let rec = f.root.join("eval");
    eo.record_dir = Some(rec.clone());
    let (er, _) = eval::evaluate(&f.policy, &f.key, &eo).expect("eval");
    let trials = EpisodeFile::open(report::recording_path(&rec, Task::Mouse))
        .expect("recording")
        .read_all()
        .expect("read recording");
    for ep in &episodes {
        let (scene, tick) = {
            let id = &ep.meta.episode_id;
            let t = id.rsplit("-dagger-t").next().expect("takeover tick");
            (ep.meta.seed, t.parse::<u64>().expect("tick number"))
        };
        assert!(
            takeover_ticks(0, Task::Mouse, scene, 2, 60).contains(&tick),
            "{}",
            ep.meta.episode_id
        );
        let k = er.tasks[0]
            .trials
            .iter()
            .position(|t| t.seed == scene)
            .expect("the evaluation ran this seed");
        let trial = &trials[k];
        assert_eq!(
            ep.frames[0].state, trial.frames[tick as usize].state,
            "{}: the takeover starts at the state the policy left at tick {tick}",
            ep.meta.episode_id
        );
        // … which is not where the expert's own demonstration starts: the policy moved.
        let own = expert::rollout(
            &EnvConfig::new(Task::Mouse, Setting::Easy, scene, Embodiment::G1Gripper),
            &ExpertOptions {
                record_scenes: false,
                ..ExpertOptions::default()
            },
        )
        .expect("expert");
        assert_ne!(ep.frames[0].state[..], own.frames[0].state[..]);
        assert!(ep.frames.len() < 600 - tick as usize + 1);
    }

    // The same files whatever the worker count.
    let o2 = opts(f.root.join("two"), 2);
    let r2 = dagger::collect(&f.policy, &f.key, &o2).expect("collect, 2 workers");
    assert_eq!((r2.episodes, r2.frames), (r.episodes, r.frames));
    let path2 = dagger::file_path(
        &o2.out_dir,
        Task::Mouse,
        Setting::Easy,
        Embodiment::G1Gripper,
    );
    assert_eq!(
        std::fs::read(&path).expect("one"),
        std::fs::read(&path2).expect("two")
    );
}

/// The takeover itself: from a world the arm has been driven away in, the expert still
/// finishes the task, and a hand that holds something is seen as holding.
#[test]
fn the_expert_recovers_from_a_displaced_arm() {
    let cfg = EnvConfig::new(Task::Mouse, Setting::Easy, 3, Embodiment::G1Gripper);
    let mut env = Env::new(cfg.clone()).expect("env");
    let mut a = env.state();
    // The right arm's commanded position 6 cm off along one axis, for 30 ticks.
    let pose = joyra_deploy::sim::robot::ArmSide::Right
        .pose_group()
        .range();
    a[pose.start + 1] += 0.06;
    for _ in 0..30 {
        env.step(&a).expect("step");
    }
    assert!(!expert::holding(&env));
    let moved = env.state();
    let r = expert::takeover(
        env,
        &ExpertOptions {
            record_scenes: false,
            ..ExpertOptions::default()
        },
    )
    .expect("takeover");
    assert!(r.success, "the expert finishes from a displaced arm");
    assert_eq!(r.frames[0].state, moved);
    assert_eq!(r.frames[0].tick, 30);
    // In the expert's own demo, some tick holds the mouse.
    let mut env = Env::new(cfg).expect("env");
    let demo = expert::rollout(
        env.config(),
        &ExpertOptions {
            record_scenes: false,
            ..ExpertOptions::default()
        },
    )
    .expect("demo");
    let mut held = false;
    for fr in &demo.frames {
        env.step(&fr.action).expect("replay");
        held |= expert::holding(&env);
    }
    assert!(held);
}

#[test]
fn bad_options_are_refused() {
    let f = fixture();
    for (what, edit) in [
        (
            "rollouts",
            (|o: &mut DaggerOptions| o.rollouts = 0) as fn(&mut DaggerOptions),
        ),
        ("takeovers", |o| o.takeovers = 0),
        ("takeover_until", |o| o.takeover_until = 1.5),
        ("replan_every", |o| o.replan_every = Some(0)),
    ] {
        let mut o = opts(f.root.join(what), 1);
        edit(&mut o);
        match dagger::collect(&f.policy, &f.key, &o) {
            Err(DaggerError::Options(m)) => assert!(m.contains(what), "{what}: {m}"),
            other => panic!("{what}: wrong result {:?}", other.map(|r| r.episodes)),
        }
    }
    // Two-arm tasks on a one-arm robot.
    let mut o = opts(f.root.join("arms"), 1);
    o.tasks = vec![Task::Remedy];
    o.embodiment = Embodiment::SingleArmGripper;
    assert!(matches!(
        dagger::collect(&f.policy, &f.key, &o),
        Err(DaggerError::Options(_))
    ));
}
