//! `joyra sim render` and `joyra sim contact-sheet` through the library: PNGs that decode to
//! what the renderer drew, Hard differing from Easy, and clear errors on bad input.

use joyra_deploy::cli::{
    contact_sheet, render_frame, run_contact_sheet, run_render, ContactSheetArgs, RenderArgs,
};
use joyra_deploy::datagen::DatagenError;

fn args(task: &str, setting: &str, out: std::path::PathBuf) -> RenderArgs {
    RenderArgs {
        task: task.into(),
        setting: setting.into(),
        seed: 3,
        camera: "head".into(),
        size: 48,
        embodiment: "g1_gripper".into(),
        out,
    }
}

fn decode(path: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).expect("the PNG was just written");
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .expect("valid PNG header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("valid PNG data");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn render_writes_a_png_of_the_frame_and_is_deterministic() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("frame.png");
    let a = args("cup", "hard", out.clone());
    run_render(&a).expect("render");
    let (w, h, rgb) = decode(&out);
    assert_eq!((w, h), (48, 48));
    let (_, _, direct) = render_frame(&a).expect("render");
    assert_eq!(rgb, direct);
    let distinct: std::collections::BTreeSet<[u8; 3]> =
        rgb.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(
        distinct.len() > 20,
        "a task scene has many colours, got {}",
        distinct.len()
    );
}

#[test]
fn hard_differs_from_easy_and_seeds_differ_in_hard() {
    let dir = tempfile::tempdir().expect("temp dir");
    let p = dir.path().join("x.png");
    let easy = render_frame(&args("mouse", "easy", p.clone()))
        .expect("easy")
        .2;
    let hard = render_frame(&args("mouse", "hard", p.clone()))
        .expect("hard")
        .2;
    assert_ne!(easy, hard);
    let mut other = args("mouse", "hard", p);
    other.seed = 4;
    assert_ne!(hard, render_frame(&other).expect("hard seed 4").2);
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().expect("temp dir");
    let p = dir.path().join("x.png");
    let e = render_frame(&args("laundry", "easy", p.clone())).unwrap_err();
    assert!(matches!(e, DatagenError::UnknownTask { .. }), "{e}");
    assert!(
        e.to_string().contains("laundry") && e.to_string().contains("headphones"),
        "{e}"
    );
    let e = render_frame(&args("cup", "medium", p.clone())).unwrap_err();
    assert!(matches!(e, DatagenError::UnknownSetting { .. }), "{e}");
    let mut a = args("cup", "easy", p.clone());
    a.camera = "belly".into();
    let e = render_frame(&a).unwrap_err();
    assert!(
        e.to_string().contains("belly") && e.to_string().contains("head"),
        "{e}"
    );
    let mut a = args("cup", "easy", p.clone());
    a.size = 1000;
    assert!(matches!(
        render_frame(&a).unwrap_err(),
        DatagenError::BadOption {
            option: "--size",
            ..
        }
    ));
    let mut a = args("cup", "easy", p);
    a.embodiment = "octopus".into();
    assert!(render_frame(&a)
        .unwrap_err()
        .to_string()
        .contains("octopus"));
    let a = args("cup", "easy", dir.path().join("no/such/dir/x.png"));
    let e = run_render(&a).unwrap_err();
    assert!(matches!(e, DatagenError::Output { .. }), "{e}");
    assert!(e.to_string().contains("no/such/dir"), "{e}");
}

#[test]
fn contact_sheet_tiles_every_task_and_setting() {
    let (w, h, rgb) = contact_sheet(16, 1).expect("sheet");
    // 2 columns (Easy, Hard) × 6 rows of 16 px tiles with 2 px gaps.
    assert_eq!((w, h), (2 * 16 + 3 * 2, 6 * 16 + 7 * 2));
    assert_eq!(rgb.len(), (w * h * 3) as usize);
    // Every tile differs from its neighbours.
    let tile = |c: u32, r: u32| -> Vec<u8> {
        let (x0, y0) = (2 + c * 18, 2 + r * 18);
        (0..16)
            .flat_map(|y| {
                let s = (((y0 + y) * w + x0) * 3) as usize;
                rgb[s..s + 48].to_vec()
            })
            .collect()
    };
    for r in 0..6 {
        assert_ne!(tile(0, r), tile(1, r), "row {r}: easy == hard");
        if r > 0 {
            assert_ne!(tile(0, r), tile(0, r - 1), "rows {r} and {} equal", r - 1);
        }
    }
    assert!(matches!(
        contact_sheet(16, 0).unwrap_err(),
        DatagenError::BadOption { .. }
    ));
}

/// Writes the committed contact sheet when `JOYRA_WRITE_CONTACT_SHEET` names a path (used to
/// refresh `docs/contact_sheet.png`); otherwise writes a small one to a temporary directory.
#[test]
fn contact_sheet_command_writes_a_png() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (out, size) = match std::env::var("JOYRA_WRITE_CONTACT_SHEET") {
        Ok(p) => (std::path::PathBuf::from(p), 128),
        Err(_) => (dir.path().join("sheet/contact.png"), 24),
    };
    run_contact_sheet(&ContactSheetArgs {
        out: out.clone(),
        size,
        seeds: 2,
    })
    .expect("sheet");
    let (w, h, _) = decode(&out);
    assert_eq!((w, h), (4 * size + 5 * 2, 6 * size + 7 * 2));
}
