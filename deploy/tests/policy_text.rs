//! A policy states its subtask before acting only if it was trained to (ModelConfig's
//! `subtask_text`): without it the runtime shows the expert `[BOS, SEP]`, as training did, and
//! decodes nothing; with it the runtime forces BOS and decodes. Relative-action statistics
//! travel with the export and the chunk comes back in robot units around the state.

use joyra_checkpoint::signing::{generate_keypair, load_signing_key, load_verifying_key};
use joyra_deploy::runtime::plain_tokenizers;
use joyra_deploy::runtime::policy::{
    export_vla, ActionSpaceSpec, ExportParts, Policy, PolicyObservation,
};
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::config::ModelConfig;
use joyra_model::normalize::{EmbodimentStats, NormStats};
use joyra_model::tokens::ImageInput;
use joyra_model::vla::Vla;

const G1: Embodiment = Embodiment::G1Gripper;

fn export(dir: &std::path::Path, subtask_text: bool, relative: bool) -> Policy {
    let mut base = ModelConfig::tiny();
    base.backbone.subtask_text = subtask_text;
    let mut norm = NormStats::new();
    norm.relative_actions = relative;
    norm.insert(G1, EmbodimentStats::default());
    export_with(dir, base, &norm)
}

fn export_with(dir: &std::path::Path, base: ModelConfig, norm: &NormStats) -> Policy {
    export_edited(dir, base, norm, |_| {})
}

/// [`export_with`], `edit` changing the model's weights before the export.
fn export_edited(
    dir: &std::path::Path,
    base: ModelConfig,
    norm: &NormStats,
    edit: impl FnOnce(&mut Vla),
) -> Policy {
    let keys = generate_keypair(&dir.join("keys")).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("secret key");
    let vk = load_verifying_key(&keys.public_path).expect("public key");
    let tokenizers = plain_tokenizers(base.flow.horizon).expect("tokenizers");
    let perturb = base.expert.state_history > 0;
    let mut vla = Vla::new(base.with_vocab_size(tokenizers.vocab_size()), 3).expect("vla");
    if perturb {
        // Zero-initialised output layers make a fresh model deaf to its inputs: perturb every
        // parameter (a fixed LCG) so that a changed input changes the chunk.
        let mut x = 12345u64;
        for v in vla.params_mut().flat_mut() {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            *v += ((x >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.2;
        }
    }
    edit(&mut vla);
    let out = dir.join("policy");
    export_vla(
        &out,
        &vla,
        &ExportParts {
            norm,
            tokenizers: &tokenizers,
            action_space: &ActionSpaceSpec::unified(&[G1]),
            source_checkpoint: "test",
            source_manifest_sha256: &"0".repeat(64),
            run_settings: &Default::default(),
            training_seeds: &joyra_sampler::splits::SeedRanges::new(),
        },
        &sk,
    )
    .expect("export");
    Policy::load(&out, &vk).expect("load")
}

/// Two 16×16 views of `rgb`.
fn two_cameras(rgb: &[u8]) -> [ImageInput<'_>; 2] {
    let view = || ImageInput {
        width: 16,
        height: 16,
        rgb,
    };
    [view(), view()]
}

#[test]
fn a_policy_without_subtask_text_sees_bos_sep_and_decodes_nothing() {
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let mut state = [0.0f32; ACTION_DIM];
    state[0] = 0.3;
    state[6] = -0.2;
    let obs = PolicyObservation {
        images: &images,
        state: &state,
        history: &[],
        instruction: "hang the headphones",
        first_images: None,
        gripper_toggles: [0, 0],
        gripper_closed: [false, false],
        waypoint_phase: Default::default(),
        oracle_keypose: None,
    };
    for (subtask_text, relative) in [(false, false), (true, false), (false, true)] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut p = export(dir.path(), subtask_text, relative);
        assert_eq!(
            p.config().backbone.subtask_text,
            subtask_text,
            "the export keeps the flag"
        );
        let ex = p.example(&obs, G1).expect("example");
        let want = if subtask_text { 1 } else { 2 };
        assert_eq!(ex.target_tokens.len(), want, "subtask_text {subtask_text}");
        assert_eq!(ex.expert_visible_targets, want);
        let out = p.plan(&obs, G1, 7).expect("act");
        if !subtask_text {
            assert_eq!(out.subtask, "", "nothing is decoded");
        }
        // Default (degenerate) statistics decode every realised dim to its mean, 0: with
        // relative actions the arm-pose dims are that offset added to the state, so the
        // chunk lands exactly `state` away from the absolute policy's.
        let mask = G1.mask();
        for row in &out.actions {
            for d in (0..ACTION_DIM).filter(|&d| !mask[d]) {
                assert_eq!(row[d], 0.0, "unrealised dim {d}");
            }
        }
        if relative {
            let dir2 = tempfile::tempdir().expect("tempdir");
            let mut abs = export(dir2.path(), subtask_text, false);
            let a = abs.plan(&obs, G1, 7).expect("act");
            for (r, q) in out.actions.iter().zip(&a.actions) {
                assert!((r[0] - q[0] - 0.3).abs() < 1e-5, "{} vs {}", r[0], q[0]);
                assert!((r[6] - q[6] + 0.2).abs() < 1e-5, "{} vs {}", r[6], q[6]);
            }
        }
    }
}

#[test]
fn a_policy_with_state_history_sees_the_motion_since_earlier_ticks() {
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let mut base = ModelConfig::tiny();
    base.expert.state_history = 2;
    base.expert.state_history_stride = 3;
    let dim = joyra_model::normalize::DimStats {
        q01: -1.0,
        q99: 1.0,
        mean: 0.0,
        std: 0.5,
    };
    let mut norm = NormStats::new();
    norm.relative_actions = true;
    norm.insert(
        G1,
        EmbodimentStats {
            state: vec![dim; ACTION_DIM],
            action: vec![dim; ACTION_DIM],
            action_steps: Vec::new(),
        },
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let mut p = export_with(dir.path(), base, &norm);
    assert_eq!(
        p.config().expert.state_history,
        2,
        "the export keeps the history"
    );
    let state = [0.2f32; ACTION_DIM];
    let obs = |history: &[[f32; ACTION_DIM]]| -> Vec<f32> {
        let o = PolicyObservation {
            images: &images,
            state: &state,
            history,
            instruction: "pick up the mouse",
            first_images: None,
            gripper_toggles: [0, 0],
            gripper_closed: [false, false],
            waypoint_phase: Default::default(),
            oracle_keypose: None,
        };
        p.example(&o, G1).expect("example").state
    };
    // The first tick (no history) and a robot that has stood still: no motion, same input.
    let still = obs(&[]);
    assert_eq!(still.len(), 3 * ACTION_DIM);
    assert_eq!(obs(&[state; 10]), still);
    // Ticks t−3 and t−6 are what count: 10 ticks of history, the hand 0.1 lower 3 ticks ago
    // and 0.3 lower 6 ticks ago (index 10 − 3 = 7 and 10 − 6 = 4).
    let mut moving = [state; 10];
    for (i, s) in moving.iter_mut().enumerate() {
        s[6] = if i <= 4 {
            -0.1
        } else if i <= 7 {
            0.1
        } else {
            0.2
        };
    }
    let seen = obs(&moving);
    assert_eq!(
        &seen[..ACTION_DIM],
        &still[..ACTION_DIM],
        "s_t is unchanged"
    );
    assert!(
        (seen[ACTION_DIM + 6] - 0.1).abs() < 1e-6,
        "{}",
        seen[ACTION_DIM + 6]
    );
    assert!(
        (seen[2 * ACTION_DIM + 6] - 0.3).abs() < 1e-6,
        "{}",
        seen[2 * ACTION_DIM + 6]
    );
    // A history shorter than a span takes its first state, as training pads with frame 0.
    let short = obs(&[moving[0], moving[9]]);
    assert!((short[ACTION_DIM + 6] - 0.3).abs() < 1e-6);
    assert!((short[2 * ACTION_DIM + 6] - 0.3).abs() < 1e-6);
    // And the motion reaches the chunk.
    let act = |history: &[[f32; ACTION_DIM]], p: &mut Policy| {
        let o = PolicyObservation {
            images: &images,
            state: &state,
            history,
            instruction: "pick up the mouse",
            first_images: None,
            gripper_toggles: [0, 0],
            gripper_closed: [false, false],
            waypoint_phase: Default::default(),
            oracle_keypose: None,
        };
        p.plan(&o, G1, 5).expect("act").actions
    };
    let (a, b) = (act(&[], &mut p), act(&moving, &mut p));
    assert_ne!(a, b, "a moving hand plans another chunk");
}

/// A policy with a keyframes' read-out hands the expert the keyframe of each arm's phase, as
/// the offset from where the arm is now: the read-out (here a constant: its map is zero, its
/// bias the keyframes) of the first frame, plus the way the arm has come since.
#[test]
fn the_keyframes_give_each_arm_the_pose_of_its_phase_from_where_it_is() {
    use joyra_model::batch::{KEYFRAMES, KEYFRAME_DIM};
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut base = ModelConfig::tiny();
    base.readouts.pixel_ridge.frames = 16;
    base.readouts.pixel_ridge.keyframes = 16;
    // Keyframe k of arm a, axis j (units of 10 cm from the first state): a + k/10 + j/100.
    let kf: Vec<f32> = (0..KEYFRAME_DIM)
        .map(|i| {
            let (a, k, j) = (i / (3 * KEYFRAMES), (i / 3) % KEYFRAMES, i % 3);
            a as f32 + k as f32 / 10.0 + j as f32 / 100.0
        })
        .collect();
    let mut norm = NormStats::new();
    norm.insert(G1, EmbodimentStats::default());
    let mut policy = export_edited(tmp.path(), base, &norm, |vla| {
        vla.params_mut()
            .load_named("expert.keyframe_ridge.b", &kf)
            .expect("bias");
    });
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let first = [0.0f32; ACTION_DIM];
    let mut state = first;
    state[6] = 0.05; // the right hand has moved 5 cm along x since the first frame
    let history = [first];
    let obs = |toggles: [usize; 2], first_images: Option<&[ImageInput<'_>]>| {
        let o = PolicyObservation {
            images: &images,
            state: &state,
            history: &history,
            instruction: "pick up the mouse",
            first_images,
            gripper_toggles: toggles,
            gripper_closed: [false, false],
            waypoint_phase: Default::default(),
            oracle_keypose: None,
        };
        policy.keyframe_keypose(&o, G1).expect("keyframes")
    };
    let k = obs([0, 2], Some(&images)).expect("a keyframe");
    let want = [0.0, 0.01, 0.02, 1.2 - 0.5, 1.21, 1.22];
    for (got, want) in k.iter().zip(want) {
        assert!((got - want).abs() < 1e-5, "{k:?}");
    }
    // Past the slots: the last one.
    let k = obs([40, 0], Some(&images)).expect("a keyframe");
    assert!(
        (k[0] - 1.1).abs() < 1e-5 && (k[3] - (1.0 - 0.5)).abs() < 1e-5,
        "{k:?}"
    );
    assert_eq!(obs([0, 0], None), None, "no first frame: nothing");
    // And it is what the policy reports as its own next keypose.
    let o = PolicyObservation {
        images: &images,
        state: &state,
        history: &history,
        instruction: "pick up the mouse",
        first_images: Some(&images),
        gripper_toggles: [0, 2],
        gripper_closed: [false, false],
        waypoint_phase: Default::default(),
        oracle_keypose: None,
    };
    let out = policy.plan(&o, G1, 1).expect("act");
    let readout = out.readout.expect("a read-out");
    assert!((readout[3] - 0.7).abs() < 1e-5, "{readout:?}");
}

/// Zero the keypose's projection onto the expert: the network itself no longer hears the
/// keypose, so whatever it changes in the chunk is the prior's.
fn deaf_to_the_keypose(vla: &mut Vla) {
    let n = vla
        .params_mut()
        .get_named("expert.pixel_ridge.proj.w")
        .expect("projection")
        .len();
    vla.params_mut()
        .load_named("expert.pixel_ridge.proj.w", &vec![0.0; n])
        .expect("zero projection");
}

/// Row `k` of `after` differs from `before` by `want(k)` in dimension `dim` and nowhere else.
fn moved_only(
    before: &[[f32; ACTION_DIM]],
    after: &[[f32; ACTION_DIM]],
    dim: usize,
    want: impl Fn(usize) -> f32,
) {
    assert_eq!(before.len(), after.len());
    for (k, (a, b)) in before.iter().zip(after).enumerate() {
        for d in 0..ACTION_DIM {
            let (delta, w) = (b[d] - a[d], if d == dim { want(k) } else { 0.0 });
            assert!(
                (delta - w).abs() < 1e-5,
                "row {k} dim {d}: {delta}, want {w}"
            );
        }
    }
}

/// A policy with the keypose prior (`keypose_prior_m_per_step`) adds to its chunk a glide of
/// each hand toward the keypose it is given, stopping there: with the keypose's projection
/// zeroed (the expert itself deaf to it), the oracle's keypose 3 cm along x moves the right
/// hand's actions by 1.25, 2.5, then 3 cm and no further, and nothing else.
#[test]
fn the_keypose_prior_glides_the_chunk_toward_the_keypose_it_is_given() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut base = ModelConfig::tiny();
    base.readouts.pixel_ridge.frames = 16;
    base.readouts.action_prior.m_per_step = Some(0.0125);
    let mut norm = NormStats::new();
    norm.insert(G1, EmbodimentStats::default());
    let mut policy = export_edited(tmp.path(), base.clone(), &norm, |vla| {
        deaf_to_the_keypose(vla);
    });
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let state = [0.0f32; ACTION_DIM];
    let mut act = |keypose: [f32; 6]| {
        let o = PolicyObservation {
            images: &images,
            state: &state,
            history: &[],
            instruction: "pick up the mouse",
            first_images: None,
            gripper_toggles: [0, 0],
            gripper_closed: [false, false],
            waypoint_phase: Default::default(),
            oracle_keypose: Some(keypose),
        };
        policy.plan(&o, G1, 1).expect("act").actions
    };
    let still = act([0.0; 6]);
    let moved = act([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]);
    assert_eq!(still.len(), base.flow.horizon);
    moved_only(&still, &moved, 6, |k| (0.0125 * (k + 1) as f32).min(0.03));
}

/// With the prior's rotations (`keypose_prior_rad_per_step`) the keyframes' read-out also
/// reads each keyframe's rotation, and the chunk turns toward the one of the arm's phase at
/// the prior's rate: here keyframe 0 of the right arm is 0.3 rad about z from the first state,
/// so its actions turn 0.075, 0.15, 0.225, then 0.3 rad more than without the first frame.
#[test]
fn the_keypose_prior_turns_the_chunk_toward_the_keyframes_rotation() {
    use joyra_model::batch::{KEYFRAMES, KEYFRAME_DIM};
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut base = ModelConfig::tiny();
    base.readouts.pixel_ridge.frames = 16;
    base.readouts.pixel_ridge.keyframes = 16;
    base.readouts.action_prior.m_per_step = Some(0.0125);
    base.readouts.action_prior.rad_per_step = Some(0.075);
    let mut norm = NormStats::new();
    norm.insert(G1, EmbodimentStats::default());
    let mut kf = vec![0.0f32; 2 * KEYFRAME_DIM];
    kf[KEYFRAME_DIM + KEYFRAMES * 3 + 2] = 0.3; // rotations, right arm, slot 0, z
    let mut policy = export_edited(tmp.path(), base.clone(), &norm, |vla| {
        deaf_to_the_keypose(vla);
        vla.params_mut()
            .load_named("expert.keyframe_ridge.b", &kf)
            .expect("keyframes with rotations");
    });
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let state = [0.0f32; ACTION_DIM];
    let mut act = |first: Option<&[ImageInput<'_>]>| {
        let o = PolicyObservation {
            images: &images,
            state: &state,
            history: &[],
            instruction: "pick up the mouse",
            first_images: first,
            gripper_toggles: [0, 0],
            gripper_closed: [false, false],
            waypoint_phase: Default::default(),
            oracle_keypose: None,
        };
        policy.plan(&o, G1, 1).expect("act").actions
    };
    let without = act(None);
    let with = act(Some(&images));
    moved_only(&without, &with, 11, |k| (0.075 * (k + 1) as f32).min(0.3));
}

/// With keyposes at waypoints (`keyframe_waypoints`) the keyframes' read-out reads every corner
/// of the commanded pose with its rotation and closedness, and the policy hands its prior the
/// waypoint of each arm's phase, advancing it as the hand arrives: here the right hand is
/// already at waypoint 0, so the phase moves to waypoint 1, a 0.3 rad turn about z, and the
/// chunk turns toward it; handed back with the hand turned, the phase moves on to waypoint 2,
/// which is closed, and waits there for the gripper.
#[test]
fn a_waypoint_policy_heads_for_the_waypoint_of_its_phase_and_advances_on_arrival() {
    use joyra_model::batch::{WAYPOINTS, WAYPOINT_DIM};
    use joyra_sampler::waypoints::{CLOSED_AT, ROTATIONS_AT};
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut base = ModelConfig::tiny();
    base.readouts.pixel_ridge.frames = 16;
    base.readouts.pixel_ridge.keyframes = 16;
    base.readouts.action_prior.m_per_step = Some(0.0125);
    base.readouts.action_prior.rad_per_step = Some(0.075);
    base.readouts.pixel_ridge.waypoints = true;
    let mut norm = NormStats::new();
    norm.insert(G1, EmbodimentStats::default());
    let mut w = vec![0.0f32; WAYPOINT_DIM];
    let (rot, grip) = (ROTATIONS_AT, CLOSED_AT);
    for k in 1..WAYPOINTS {
        w[rot + (WAYPOINTS + k) * 3 + 2] = 0.3; // right arm, rotation z
    }
    for k in 2..WAYPOINTS {
        w[(WAYPOINTS + k) * 3] = 0.2; // right arm, 2 cm along x
        w[grip + WAYPOINTS + k] = 1.0; // closed
    }
    let mut policy = export_edited(tmp.path(), base.clone(), &norm, |vla| {
        deaf_to_the_keypose(vla);
        vla.params_mut()
            .load_named("expert.keyframe_ridge.b", &w)
            .expect("waypoints");
    });
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = two_cameras(&rgb);
    let mut act = |first: Option<&[ImageInput<'_>]>,
                   state: &[f32; ACTION_DIM],
                   phase: joyra_deploy::runtime::waypoint_phase::WaypointPhase| {
        let o = PolicyObservation {
            images: &images,
            state,
            history: &[],
            instruction: "pick up the mouse",
            first_images: first,
            gripper_toggles: [0, 0],
            gripper_closed: [false, false],
            waypoint_phase: phase,
            oracle_keypose: None,
        };
        policy.plan(&o, G1, 1).expect("act")
    };
    let rest = [0.0f32; ACTION_DIM];
    let without = act(None, &rest, Default::default());
    let with = act(Some(&images), &rest, Default::default());
    assert_eq!(with.waypoint_phase.next[1], 1, "arrived at waypoint 0");
    moved_only(&without.actions, &with.actions, 11, |k| {
        (0.075 * (k + 1) as f32).min(0.3)
    });
    // The read-out's waypoints are offsets from the first state: the history's oldest.
    let mut turned = rest;
    turned[11] = 0.3;
    let o = PolicyObservation {
        images: &images,
        state: &turned,
        history: &[rest],
        instruction: "pick up the mouse",
        first_images: Some(&images),
        gripper_toggles: [0, 0],
        gripper_closed: [false, false],
        waypoint_phase: with.waypoint_phase,
        oracle_keypose: None,
    };
    let next = policy.plan(&o, G1, 1).expect("act");
    assert_eq!(
        next.waypoint_phase.next[1], 2,
        "arrived at waypoint 1; 2 waits for a close"
    );
    // The read-out now says waypoint 2: 2 cm along x from here (0.2 units of 10 cm).
    let readout = next.readout.expect("a read-out");
    assert!((readout[3] - 0.2).abs() < 1e-5, "{readout:?}");
}

/// `Policy::act` keeps its own episode: the first call's images are its first frame and its
/// answer is `plan` of that episode's observation; `reset` starts a new episode, so the same
/// call after it gives the same bits as the first.
#[test]
fn a_policy_keeps_its_episode_between_reset_and_act() {
    use joyra_deploy::runtime::episode::{Episode, Observation};
    let dir = tempfile::tempdir().expect("tempdir");
    let mut p = export(dir.path(), true, true);
    let (rgb_a, rgb_b) = (vec![90u8; 16 * 16 * 3], vec![20u8; 16 * 16 * 3]);
    let (cams_a, cams_b) = (two_cameras(&rgb_a), two_cameras(&rgb_b));
    let mut state = [0.0f32; ACTION_DIM];
    state[0] = 0.3;
    let at = |images| Observation {
        images,
        state: &state,
        instruction: "pick up the cup",
    };
    let first = p.act(&at(&cams_a), G1, 3).expect("act");
    // By hand: the same episode, planned statelessly.
    let mut ep = Episode::new(&state);
    ep.keep_first_frame(&at(&cams_a));
    let frame = ep.first_frame();
    let by_hand = p
        .plan(&ep.observation(&at(&cams_a), &frame, None), G1, 3)
        .expect("plan");
    assert_eq!(first, by_hand, "act is plan of its episode");
    p.executed(&state, &first.actions[0]);
    let _later = p.act(&at(&cams_b), G1, 3).expect("act later");
    p.reset();
    let again = p.act(&at(&cams_a), G1, 3).expect("act after reset");
    assert_eq!(again, first, "reset starts a new episode");
}
