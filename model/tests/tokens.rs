//! Tokenizers: BPE text round trips, location tokens (and their text form through the joint
//! vocabulary), FAST round trip within its stated error and repair of malformed sequences,
//! serde of the joint vocabulary, and `build_example`.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::tokens::bpe::Bpe;
use joyra_model::tokens::fast::DecodeReport;
use joyra_model::tokens::text::{self, pre_tokenize};
use joyra_model::tokens::*;
use proptest::prelude::*;

const CORPUS: &[&str] = &[
    "put the headphones on the stand",
    "pick up the mouse and place it on the pad",
    "pick up the cup",
    "place the cup on the coaster",
    "put the croissant in the basket",
    "sweep the food scraps into the bin",
    "hand over the remedy box",
    "What colour is the cup? red",
    "How many cups are on the table? 3",
    "Point to the mouse. <loc_012><loc_200>",
    "Where is the cup? <loc_010><loc_020><loc_100><loc_120>",
];

fn text_tokenizer() -> TextTokenizer {
    let corpus: Vec<&str> = CORPUS.iter().copied().cycle().take(200).collect();
    TextTokenizer::train(corpus.into_iter(), 400).unwrap()
}

/// A smooth chunk: minimum-jerk moves per realised dim plus a gripper step, in [-1, 1].
fn smooth_chunk(h: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32
    };
    let mask = Embodiment::G1Gripper.mask();
    let mut c = vec![0.0f32; h * ACTION_DIM];
    for d in 0..ACTION_DIM {
        if !mask[d] {
            continue;
        }
        let (a, b) = (rnd() * 1.6 - 0.8, rnd() * 1.6 - 0.8);
        let step_at = (rnd() * h as f32) as usize;
        for n in 0..h {
            let t = n as f32 / (h - 1) as f32;
            let mj = 10.0 * t.powi(3) - 15.0 * t.powi(4) + 6.0 * t.powi(5);
            c[n * ACTION_DIM + d] = if d == 12 || d == 13 {
                if n < step_at {
                    -1.0
                } else {
                    1.0
                }
            } else {
                a + (b - a) * mj
            };
        }
    }
    c
}

fn fast_tokenizer(h: usize) -> FastTokenizer {
    let chunks: Vec<Vec<f32>> = (0..60).map(|i| smooth_chunk(h, i)).collect();
    let config = FastConfig {
        horizon: h,
        vocab_size: 300,
        ..FastConfig::default()
    };
    FastTokenizer::train(chunks.iter().map(Vec::as_slice), config).unwrap()
}

fn joint() -> Tokenizers {
    Tokenizers::new(
        text_tokenizer(),
        LocationTokenizer::default(),
        fast_tokenizer(8),
    )
}

#[test]
fn pre_tokenize_covers_the_input() {
    let s = "  pick up  the cup!! 42x\n";
    let words = pre_tokenize(s);
    assert_eq!(words.concat(), s);
    assert!(words.contains(&" pick"));
    assert!(words.contains(&" cup"));
    assert!(words.contains(&" 42"));
    assert!(words.contains(&"x"));
    assert!(words.contains(&"!!"));
}

#[test]
fn bpe_text_round_trip_and_compression() {
    let tok = text_tokenizer();
    assert!(
        tok.vocab_size() > text::MIN_VOCAB,
        "training learned merges"
    );
    assert!(tok.vocab_size() <= 400);
    for s in CORPUS {
        let ids = tok.encode(s);
        assert_eq!(tok.decode(&ids), *s);
        assert!(
            ids.len() < s.len(),
            "seen text compresses: {} ids for {} bytes",
            ids.len(),
            s.len()
        );
        assert!(ids
            .iter()
            .all(|&id| id >= text::N_SPECIAL && (id as usize) < tok.vocab_size()));
    }
    // Unseen text, including non-ASCII, still round-trips (byte level).
    let unseen = "Stack the blue bowl — 2 × quickly ☕";
    assert_eq!(tok.decode(&tok.encode(unseen)), unseen);
    // Specials are skipped when decoding.
    let mut ids = vec![text::BOS];
    ids.extend(tok.encode("cup"));
    ids.push(text::EOS);
    assert_eq!(tok.decode(&ids), "cup");
}

proptest! {
    #[test]
    fn bpe_round_trip_any_string(s in "\\PC{0,40}") {
        let tok = text_tokenizer();
        prop_assert_eq!(tok.decode(&tok.encode(&s)), s);
    }

    #[test]
    fn location_point_round_trip(x in 0.0f32..1.0, y in 0.0f32..1.0, bins in prop::sample::select(vec![256u32, 1024])) {
        let loc = LocationTokenizer::new(bins).unwrap();
        let (bx, by) = loc.decode_point(loc.encode_point(x, y));
        let tol = 0.5 / bins as f32 + 1e-6;
        prop_assert!((bx - x).abs() <= tol && (by - y).abs() <= tol);
        let (px, py) = loc.parse_point(&loc.format_point(x, y)).unwrap();
        prop_assert_eq!((px, py), (bx, by));
    }
}

#[test]
fn bpe_training_is_deterministic_and_checks_symbols() {
    let words = vec![(vec![1, 2, 1, 2, 3], 3u64), (vec![2, 3, 2, 3], 2)];
    let a = Bpe::train(4, words.clone(), 8, 1).unwrap();
    let b = Bpe::train(4, words.into_iter().rev(), 8, 1).unwrap();
    assert_eq!(a, b);
    assert_eq!(
        a.merges()[0],
        (2, 3),
        "(2,3) occurs 3·1 + 2·2 = 7 times, (1,2) 6"
    );
    assert!(matches!(
        Bpe::train(4, vec![(vec![1, 9], 1)], 8, 1),
        Err(TokenError::SymbolOutOfRange {
            symbol: 9,
            index: 1,
            base_size: 4
        })
    ));
    assert!(matches!(
        Bpe::from_merges(4, vec![(1, 7)]),
        Err(TokenError::InvalidMerge { index: 0, .. })
    ));
}

#[test]
fn location_boxes_and_text_form() {
    let loc = LocationTokenizer::default();
    assert_eq!(loc.token_text(7), "<loc_007>");
    assert_eq!(
        LocationTokenizer::new(1024).unwrap().token_text(7),
        "<loc_0007>"
    );
    let b = [0.1, 0.2, 0.55, 0.9];
    let back = loc.parse_box(&loc.format_box(b)).unwrap();
    for (x, y) in b.iter().zip(back) {
        assert!((x - y).abs() <= 0.5 / 256.0 + 1e-6);
    }
    assert_eq!(loc.bin(-3.0), 0);
    assert_eq!(loc.bin(7.0), 255);
    assert_eq!(loc.bin(f32::NAN), 0);
    assert_eq!(loc.parse_prefix("<loc_256>"), None, "bin past the end");
    assert_eq!(loc.parse_prefix("<loc_12"), None);
    assert!(loc.parse_point("<loc_001>").is_none());
    assert!(LocationTokenizer::new(1).is_err());
}

#[test]
fn location_text_round_trips_through_the_joint_vocabulary() {
    let v = joint();
    let answer =
        "the mouse is at <loc_012><loc_200>, the cup in <loc_010><loc_020><loc_100><loc_120>.";
    let ids = v.encode_text(answer);
    let loc = v.location_range();
    let loc_ids: Vec<u32> = ids.iter().copied().filter(|id| loc.contains(id)).collect();
    assert_eq!(loc_ids, [12, 200, 10, 20, 100, 120].map(|b| loc.start + b));
    assert_eq!(v.decode_text(&ids), answer);
    // An out-of-range bin stays text.
    let ids = v.encode_text("<loc_999>");
    assert!(ids.iter().all(|id| v.text_range().contains(id)));
    assert_eq!(v.decode_text(&ids), "<loc_999>");
}

#[test]
fn fast_round_trip_within_stated_error() {
    for h in [8usize, 16] {
        let fast = fast_tokenizer(h);
        let scale = fast.config().scale;
        for seed in 1000..1020 {
            let chunk = smooth_chunk(h, seed);
            let ids = fast.encode(&chunk).unwrap();
            let (back, report) = fast.decode_report(&ids);
            assert!(report.is_clean(), "{report:?}");
            assert_eq!(back.len(), chunk.len());
            let sq: f32 = chunk.iter().zip(&back).map(|(a, b)| (a - b).powi(2)).sum();
            let rmse = (sq / chunk.len() as f32).sqrt();
            // Stated bound: RMS error ≤ 1/(2·scale) (rounding, orthonormal DCT).
            assert!(rmse <= 0.5 / scale, "H={h} seed={seed}: rmse {rmse}");
            assert!(
                ids.len() * 2 < chunk.len(),
                "BPE compresses: {} ids for {} values",
                ids.len(),
                chunk.len()
            );
        }
    }
}

#[test]
fn fast_dct_is_orthonormal_and_low_frequencies_come_first() {
    let fast = fast_tokenizer(8);
    // A constant chunk has only coefficient 0 (the first ACTION_DIM entries) non-zero.
    let chunk = vec![0.5f32; 8 * ACTION_DIM];
    let q = fast.quantize(&chunk).unwrap();
    let expected = (0.5 * 8f32.sqrt() * 10.0).round() as i32;
    assert!(
        q[..ACTION_DIM].iter().all(|&c| c == expected),
        "{:?}",
        &q[..ACTION_DIM]
    );
    assert!(q[ACTION_DIM..].iter().all(|&c| c == 0));
    assert_eq!(fast.dequantize(&q).len(), chunk.len());
}

#[test]
fn fast_truncated_sequence_keeps_the_shape_of_the_motion() {
    let fast = fast_tokenizer(16);
    let chunk = smooth_chunk(16, 7);
    let ids = fast.encode(&chunk).unwrap();
    let (back, report) = fast.decode_report(&ids[..ids.len() / 2]);
    assert!(report.missing_coefficients > 0);
    assert_eq!(back.len(), chunk.len());
    assert!(back.iter().any(|v| *v != 0.0), "not all zeros");
    let energy: f32 = chunk.iter().map(|v| v * v).sum();
    let err: f32 = chunk.iter().zip(&back).map(|(a, b)| (a - b).powi(2)).sum();
    assert!(
        err < 0.5 * energy,
        "half the tokens keep most of the signal: err {err} energy {energy}"
    );
}

#[test]
fn fast_repairs_unknown_and_extra_tokens() {
    let fast = fast_tokenizer(8);
    let chunk = smooth_chunk(8, 3);
    let mut ids = fast.encode(&chunk).unwrap();
    ids.extend_from_slice(&ids.clone());
    let (back, report) = fast.decode_report(&ids);
    assert!(report.extra_coefficients > 0);
    assert_eq!(
        back,
        fast.decode(&ids[..ids.len() / 2]),
        "extras are dropped"
    );
    let (back, report) = fast.decode_report(&[u32::MAX, 5, 100_000]);
    assert_eq!(report.unknown_ids, 2);
    assert_eq!(back.len(), 8 * ACTION_DIM);
    assert!(DecodeReport::default().is_clean());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn fast_decodes_token_soup_to_a_finite_chunk(ids in prop::collection::vec(0u32..2000, 0..400)) {
        let v = joint();
        let chunk = v.fast().decode(&ids);
        prop_assert_eq!(chunk.len(), v.fast().config().horizon * ACTION_DIM);
        prop_assert!(chunk.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)));
        let chunk = v.decode_actions(&ids);
        prop_assert_eq!(chunk.len(), v.fast().config().horizon * ACTION_DIM);
        prop_assert!(chunk.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn fast_config_is_validated() {
    let bad = FastConfig {
        vocab_size: 10,
        ..FastConfig::default()
    };
    assert!(matches!(
        FastTokenizer::train(std::iter::empty(), bad),
        Err(TokenError::VocabTooSmall { .. })
    ));
    let cfg = FastConfig {
        horizon: 8,
        ..FastConfig::default()
    };
    assert!(matches!(
        FastTokenizer::train(std::iter::empty(), cfg),
        Err(TokenError::EmptyTrainingSet { .. })
    ));
    let short = vec![0.0f32; 10];
    assert!(matches!(
        FastTokenizer::train(std::iter::once(short.as_slice()), cfg),
        Err(TokenError::Shape {
            expected: 256,
            got: 10,
            ..
        })
    ));
    let fast = fast_tokenizer(8);
    let mut c = smooth_chunk(8, 1);
    c[5] = f32::INFINITY;
    assert!(matches!(
        fast.encode(&c),
        Err(TokenError::NonFinite { index: 5, .. })
    ));
}

#[test]
fn joint_vocabulary_layout_and_serde() {
    let v = joint();
    assert_eq!(v.text_range().start, 0);
    assert_eq!(v.location_range().start, v.text_range().end);
    assert_eq!(v.fast_range().start, v.location_range().end);
    assert_eq!(v.vocab_size(), v.text().vocab_size() + 256 + 300);
    let json = v.to_json().unwrap();
    let back = Tokenizers::from_json(&json).unwrap();
    assert_eq!(back, v);
    let chunk = smooth_chunk(8, 11);
    assert_eq!(
        back.encode_actions(&chunk).unwrap(),
        v.encode_actions(&chunk).unwrap()
    );

    let dir = std::env::temp_dir().join(format!("joyra-tok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tokenizers.json");
    v.save(&path).unwrap();
    assert_eq!(Tokenizers::load(&path).unwrap(), v);
    std::fs::remove_dir_all(&dir).unwrap();

    // A corrupt merge table is refused, not loaded.
    let corrupt = json.replacen("\"merges\":[[", "\"merges\":[[99999,", 1);
    assert!(matches!(
        Tokenizers::from_json(&corrupt),
        Err(TokenError::Json { .. })
    ));
    assert!(matches!(
        Tokenizers::load(std::path::Path::new("/nonexistent/t.json")),
        Err(TokenError::Io { .. })
    ));
}

fn image(w: u32, h: u32) -> Vec<u8> {
    (0..w * h * 3).map(|i| (i % 251) as u8).collect()
}

#[test]
fn build_example_robot_sample() {
    let v = joint();
    let rgb = image(20, 10);
    let images = [
        ImageInput {
            width: 20,
            height: 10,
            rgb: &rgb,
        },
        ImageInput {
            width: 20,
            height: 10,
            rgb: &rgb,
        },
    ];
    let chunk = smooth_chunk(8, 5);
    let mask: Vec<f32> = (0..8)
        .flat_map(|_| Embodiment::G1Gripper.mask_f32())
        .collect();
    let state = vec![0.1f32; ACTION_DIM];
    let input = ExampleInput {
        images: &images,
        instruction: "pick up the cup",
        subtask: Some("place the cup on the coaster"),
        vqa: None,
        state: &state,
        actions: Some((&chunk, &mask)),
    };
    let limits = ExampleLimits {
        image_size: 16,
        with_fast: true,
        max_prefix: 64,
        max_target: 256,
    };
    let ex = v.build_example(&input, &limits).unwrap();
    assert_eq!(ex.images.len(), 2);
    assert_eq!(ex.images[0].len(), 3 * 16 * 16);
    assert!(ex.images[0].iter().all(|x| (-1.0..=1.0).contains(x)));
    assert_eq!(ex.prefix_tokens, v.encode_text("pick up the cup"));
    let subtask = v.encode_text("place the cup on the coaster");
    assert_eq!(ex.target_tokens[0], v.bos_id());
    assert_eq!(&ex.target_tokens[1..1 + subtask.len()], subtask.as_slice());
    assert_eq!(ex.target_tokens[1 + subtask.len()], v.sep_id());
    assert_eq!(ex.expert_visible_targets, subtask.len() + 2);
    assert_eq!(*ex.target_tokens.last().unwrap(), v.eos_id());
    let fast_part = &ex.target_tokens[ex.expert_visible_targets..ex.target_tokens.len() - 1];
    assert_eq!(fast_part, v.encode_actions(&chunk).unwrap().as_slice());
    assert_eq!(ex.target_mask.len(), ex.target_tokens.len());
    assert_eq!(ex.target_mask[0], 0.0);
    assert!(ex.target_mask[1..].iter().all(|&m| m == 1.0));
    assert_eq!(ex.actions, chunk);
    assert_eq!(ex.action_mask, mask);
    let (text, decoded) = v.split_generated(&ex.target_tokens);
    assert_eq!(text, "place the cup on the coaster");
    assert_eq!(decoded.len(), chunk.len());

    // Truncation: BOS, SEP, EOS stay; FAST is cut first.
    let tight = ExampleLimits {
        max_target: subtask.len() + 5,
        max_prefix: 3,
        ..limits
    };
    let ex = v.build_example(&input, &tight).unwrap();
    assert_eq!(ex.target_tokens.len(), subtask.len() + 5);
    assert_eq!(ex.prefix_tokens.len(), 3);
    assert_eq!(*ex.target_tokens.last().unwrap(), v.eos_id());
    assert_eq!(ex.target_tokens[subtask.len() + 1], v.sep_id());

    // Without FAST: BOS + subtask + SEP + EOS.
    let no_fast = ExampleLimits {
        with_fast: false,
        ..limits
    };
    let ex = v.build_example(&input, &no_fast).unwrap();
    assert_eq!(ex.target_tokens.len(), subtask.len() + 3);
}

#[test]
fn build_example_vqa_sample() {
    let v = joint();
    let rgb = image(4, 4);
    let images = [ImageInput {
        width: 4,
        height: 4,
        rgb: &rgb,
    }];
    let state = vec![0.0f32; ACTION_DIM];
    let input = ExampleInput {
        images: &images,
        instruction: "",
        subtask: None,
        vqa: Some(("Point to the mouse.", "<loc_012><loc_200>")),
        state: &state,
        actions: None,
    };
    let limits = ExampleLimits {
        image_size: 8,
        with_fast: true,
        max_prefix: 64,
        max_target: 64,
    };
    let ex = v.build_example(&input, &limits).unwrap();
    assert_eq!(ex.prefix_tokens, v.encode_text("Point to the mouse."));
    let loc0 = v.location_range().start;
    assert_eq!(
        ex.target_tokens,
        vec![v.bos_id(), loc0 + 12, loc0 + 200, v.eos_id()]
    );
    assert_eq!(ex.expert_visible_targets, 0);
    assert!(ex.actions.is_empty() && ex.action_mask.is_empty());
}

#[test]
fn build_example_rejects_bad_input() {
    let v = joint();
    let rgb = image(4, 4);
    let state = vec![0.0f32; ACTION_DIM];
    let limits = ExampleLimits {
        image_size: 8,
        with_fast: true,
        max_prefix: 64,
        max_target: 64,
    };
    let short = [ImageInput {
        width: 5,
        height: 4,
        rgb: &rgb,
    }];
    let base = ExampleInput {
        images: &short,
        instruction: "x",
        subtask: None,
        vqa: None,
        state: &state,
        actions: None,
    };
    assert!(matches!(
        v.build_example(&base, &limits),
        Err(TokenError::BadImage {
            index: 0,
            expected: 60,
            got: 48,
            ..
        })
    ));
    let ok_images = [ImageInput {
        width: 4,
        height: 4,
        rgb: &rgb,
    }];
    let bad_state = [0.0f32; 3];
    let input = ExampleInput {
        images: &ok_images,
        state: &bad_state,
        ..base
    };
    assert!(matches!(
        v.build_example(&input, &limits),
        Err(TokenError::Shape { what: "state", .. })
    ));
    let chunk = vec![0.0f32; 4 * ACTION_DIM];
    let input = ExampleInput {
        images: &ok_images,
        actions: Some((&chunk, &chunk)),
        ..base
    };
    assert!(matches!(
        v.build_example(&input, &limits),
        Err(TokenError::Shape {
            what: "fast chunk",
            ..
        })
    ));
    let mask = vec![1.0f32; 3];
    let input = ExampleInput {
        images: &ok_images,
        actions: Some((&chunk, &mask)),
        ..base
    };
    assert!(matches!(
        v.build_example(&input, &limits),
        Err(TokenError::Shape {
            what: "action mask",
            ..
        })
    ));
    let input = ExampleInput {
        images: &ok_images,
        ..base
    };
    let tiny = ExampleLimits {
        max_target: 2,
        ..limits
    };
    assert!(matches!(
        v.build_example(&input, &tiny),
        Err(TokenError::BadConfig {
            field: "max_target",
            ..
        })
    ));
}

#[test]
fn image_resize_is_bilinear_and_scaled() {
    let v = joint();
    // A 2×1 image: black then white; resized to 4×4 the columns ramp.
    let rgb = [0u8, 0, 0, 255, 255, 255];
    let images = [ImageInput {
        width: 2,
        height: 1,
        rgb: &rgb,
    }];
    let state = vec![0.0f32; ACTION_DIM];
    let input = ExampleInput {
        images: &images,
        instruction: "",
        subtask: None,
        vqa: None,
        state: &state,
        actions: None,
    };
    let limits = ExampleLimits {
        image_size: 4,
        with_fast: false,
        max_prefix: 8,
        max_target: 8,
    };
    let ex = v.build_example(&input, &limits).unwrap();
    let row: Vec<f32> = ex.images[0][0..4].to_vec();
    assert_eq!(row[0], -1.0);
    assert_eq!(row[3], 1.0);
    assert!(row[1] > -1.0 && row[1] < row[2] && row[2] < 1.0, "{row:?}");
    // Channels are planes (CHW): the green plane equals the red one here.
    assert_eq!(&ex.images[0][16..20], row.as_slice());
}
