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
    let keys = generate_keypair(&dir.join("keys")).expect("keys");
    let sk = load_signing_key(&keys.secret_path).expect("secret key");
    let vk = load_verifying_key(&keys.public_path).expect("public key");
    let mut base = ModelConfig::tiny();
    base.subtask_text = subtask_text;
    let tokenizers = plain_tokenizers(base.horizon).expect("tokenizers");
    let vla = Vla::new(base.with_vocab_size(tokenizers.vocab_size()), 3).expect("vla");
    let mut norm = NormStats::new();
    norm.relative_actions = relative;
    norm.insert(G1, EmbodimentStats::default());
    let out = dir.join("policy");
    export_vla(
        &out,
        &vla,
        &ExportParts {
            norm: &norm,
            tokenizers: &tokenizers,
            action_space: &ActionSpaceSpec::unified(&[G1]),
            source_checkpoint: "test",
            source_manifest_sha256: &"0".repeat(64),
        },
        &sk,
    )
    .expect("export");
    Policy::load(&out, &vk).expect("load")
}

#[test]
fn a_policy_without_subtask_text_sees_bos_sep_and_decodes_nothing() {
    let rgb = vec![90u8; 16 * 16 * 3];
    let images = [
        ImageInput {
            width: 16,
            height: 16,
            rgb: &rgb,
        },
        ImageInput {
            width: 16,
            height: 16,
            rgb: &rgb,
        },
    ];
    let mut state = [0.0f32; ACTION_DIM];
    state[0] = 0.3;
    state[6] = -0.2;
    let obs = PolicyObservation {
        images: &images,
        state: &state,
        instruction: "hang the headphones",
    };
    for (subtask_text, relative) in [(false, false), (true, false), (false, true)] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut p = export(dir.path(), subtask_text, relative);
        assert_eq!(
            p.config().subtask_text,
            subtask_text,
            "the export keeps the flag"
        );
        let ex = p.example(&obs, G1).expect("example");
        let want = if subtask_text { 1 } else { 2 };
        assert_eq!(ex.target_tokens.len(), want, "subtask_text {subtask_text}");
        assert_eq!(ex.expert_visible_targets, want);
        let out = p.act(&obs, G1, 7).expect("act");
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
            let a = abs.act(&obs, G1, 7).expect("act");
            for (r, q) in out.actions.iter().zip(&a.actions) {
                assert!((r[0] - q[0] - 0.3).abs() < 1e-5, "{} vs {}", r[0], q[0]);
                assert!((r[6] - q[6] + 0.2).abs() < 1e-5, "{} vs {}", r[6], q[6]);
            }
        }
    }
}
