//! Episode → MCAP → Episode round trips, determinism, and corrupt files giving errors.

mod common;

use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::Source;
use joyra_sampler::{EpisodeFile, EpisodeWriter, McapIoError, WriterOptions};

#[test]
fn round_trip_many_episodes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("a.mcap");
    let eps = vec![
        common::episode(
            "sim-g1-cup-000001",
            Source::Sim,
            Embodiment::G1Gripper,
            7,
            2,
            8,
            6,
        ),
        common::episode("web-000002", Source::Web, Embodiment::G1Gripper, 3, 1, 5, 4),
        common::episode(
            "human-000003",
            Source::Human,
            Embodiment::HumanHand,
            5,
            1,
            4,
            4,
        ),
    ];
    // Small chunks so episodes span several chunks.
    let mut w = EpisodeWriter::create_with(
        &path,
        WriterOptions {
            chunk_bytes: 512,
            zstd_level: None,
        },
    )
    .expect("create");
    for ep in &eps {
        w.write_episode(ep).expect("write");
    }
    w.finish().expect("finish");
    let f = EpisodeFile::open(&path).expect("open");
    f.verify().expect("verify");
    assert_eq!(f.num_episodes(), 3);
    let back = f.read_all().expect("read");
    assert_eq!(back.len(), eps.len());
    for (b, e) in back.iter().zip(&eps) {
        assert!(
            b == e,
            "episode {} differs after the round trip",
            e.meta.episode_id
        );
    }
    assert_eq!(f.episode_index("web-000002"), Some(1));
}

#[test]
fn same_input_same_bytes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ep = common::episode(
        "sim-000001",
        Source::Sim,
        Embodiment::G1Dexterous,
        4,
        1,
        4,
        4,
    );
    let mut bytes = vec![];
    for name in ["x.mcap", "y.mcap"] {
        let p = dir.path().join(name);
        let mut w = EpisodeWriter::create(&p).expect("create");
        w.write_episode(&ep).expect("write");
        w.finish().expect("finish");
        bytes.push(std::fs::read(&p).expect("read"));
    }
    assert_eq!(bytes[0], bytes[1]);
}

#[test]
fn writer_rejects_bad_episodes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut w = EpisodeWriter::create(dir.path().join("bad.mcap")).expect("create");
    let good = common::episode("e1", Source::Sim, Embodiment::G1Gripper, 3, 1, 4, 4);
    let mut bad = good.clone();
    bad.frames[1].state.pop();
    assert!(matches!(
        w.write_episode(&bad),
        Err(McapIoError::InvalidEpisode { .. })
    ));
    let mut bad = good.clone();
    bad.frames[2].timestamp_ns = bad.frames[1].timestamp_ns;
    assert!(matches!(
        w.write_episode(&bad),
        Err(McapIoError::InvalidEpisode { .. })
    ));
    let mut bad = good.clone();
    bad.frames[0].images[0].rgb.pop();
    assert!(matches!(
        w.write_episode(&bad),
        Err(McapIoError::InvalidEpisode { .. })
    ));
    let mut bad = good.clone();
    bad.meta.episode_id = "a/b".into();
    assert!(matches!(
        w.write_episode(&bad),
        Err(McapIoError::InvalidEpisode { .. })
    ));
    w.write_episode(&good).expect("good episode");
    assert!(
        matches!(
            w.write_episode(&good),
            Err(McapIoError::InvalidEpisode { .. })
        ),
        "duplicate id"
    );
    w.finish().expect("finish");
}

fn write_one(path: &std::path::Path) {
    let ep = common::episode("e1", Source::Real, Embodiment::G1Gripper, 6, 1, 6, 6);
    let mut w = EpisodeWriter::create_with(
        path,
        WriterOptions {
            chunk_bytes: 256,
            zstd_level: None,
        },
    )
    .expect("create");
    w.write_episode(&ep).expect("write");
    w.finish().expect("finish");
}

#[test]
fn truncated_and_random_files_are_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("t.mcap");
    write_one(&path);
    let full = std::fs::read(&path).expect("read");
    for cut in [0, 1, 8, 20, full.len() / 3, full.len() / 2, full.len() - 1] {
        std::fs::write(&path, &full[..cut]).expect("write");
        let r = EpisodeFile::open(&path).and_then(|f| f.verify().map(|_| f));
        let err = r.expect_err("truncated file must not open");
        assert!(
            err.to_string().contains("t.mcap"),
            "error names the file: {err}"
        );
    }
    let mut state = 12345u64;
    let noise: Vec<u8> = (0..5000)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as u8
        })
        .collect();
    std::fs::write(&path, &noise).expect("write");
    assert!(EpisodeFile::open(&path).is_err());
}

#[test]
fn flipped_bytes_never_panic() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("f.mcap");
    write_one(&path);
    let full = std::fs::read(&path).expect("read");
    let mut failures = 0;
    for i in (0..full.len()).step_by(7) {
        let mut b = full.clone();
        b[i] ^= 0x5a;
        std::fs::write(&path, &b).expect("write");
        // Must return, Ok or Err, never panic.
        let r = EpisodeFile::open(&path).and_then(|f| {
            f.verify()?;
            f.read_all()
        });
        if r.is_err() {
            failures += 1;
        }
    }
    assert!(failures > 0, "some flipped bytes must be detected");
}
