//! The algorithm of [`RecursiveHalving`] apart from the transports: ranks as threads over an
//! in-process channel link, power-of-two and other world sizes, against the fixed tree.

use super::*;
use std::collections::HashMap;
use std::sync::mpsc;

/// An in-process link over channels, to test the algorithm apart from the transports.
struct ChanLink {
    rank: usize,
    tx: Vec<mpsc::Sender<(usize, Tag, Vec<f32>)>>,
    rx: mpsc::Receiver<(usize, Tag, Vec<f32>)>,
    stash: HashMap<(usize, Tag), Vec<f32>>,
}

impl Link for ChanLink {
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
        self.tx[peer]
            .send((self.rank, tag, data.to_vec()))
            .map_err(|e| CollectiveError::Transport {
                transport: "chan",
                op: "send".into(),
                detail: e.to_string(),
            })?;
        Ok((data.len() * 4) as u64)
    }
    fn recv(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Duration, CollectiveError> {
        let msg = loop {
            if let Some(m) = self.stash.remove(&(peer, tag)) {
                break m;
            }
            let left = until.deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left) {
                Ok((src, t, m)) => {
                    self.stash.insert((src, t), m);
                }
                Err(_) => {
                    return Err(CollectiveError::Timeout {
                        peer,
                        step,
                        round: tag.round,
                        phase: tag.phase,
                        waited_ms: 0,
                    })
                }
            }
        };
        match op {
            RecvOp::Add => tree::add_assign(dst, &msg),
            RecvOp::Copy => dst.copy_from_slice(&msg),
        }
        Ok(Duration::ZERO)
    }
}

fn data(r: usize, len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| {
            let h = ((r * 7919 + i * 104729) as u32).wrapping_mul(2654435761);
            ((h >> 8) as f32 / 16777216.0 - 0.5) * 2f32.powi((h % 23) as i32 - 11)
        })
        .collect()
}

/// Runs one all-reduce of `inputs[r]` on rank `r` of `inputs.len()` threads.
fn run_inputs(inputs: Vec<Vec<f32>>, bucket: usize) -> Vec<Vec<f32>> {
    let world = inputs.len();
    let mut txs = Vec::new();
    let mut rxs = Vec::new();
    for _ in 0..world {
        let (tx, rx) = mpsc::channel();
        txs.push(tx);
        rxs.push(rx);
    }
    let handles: Vec<_> = rxs
        .into_iter()
        .zip(inputs)
        .enumerate()
        .map(|(rank, (rx, mut buf))| {
            let link = ChanLink {
                rank,
                tx: txs.clone(),
                rx,
                stash: HashMap::new(),
            };
            std::thread::Builder::new()
                .name(format!("rank-{rank}"))
                .spawn(move || {
                    let mut c = RecursiveHalving::new(link, rank, world).expect("world");
                    c.all_reduce_sum_bucketed(&mut buf, bucket, Duration::from_secs(20))
                        .expect("all-reduce");
                    buf
                })
                .expect("spawn")
        })
        .collect();
    handles
        .into_iter()
        .map(|h| h.join().expect("join"))
        .collect()
}

fn run_world(world: usize, len: usize, bucket: usize) -> Vec<Vec<f32>> {
    run_inputs((0..world).map(|r| data(r, len)).collect(), bucket)
}

#[test]
fn recursive_halving_equals_the_fixed_tree_bit_for_bit() {
    for world in [2usize, 4, 8] {
        for (len, bucket) in [(1usize, 1usize), (13, 13), (1000, 1000), (1000, 77)] {
            let leaves: Vec<Vec<f32>> = (0..world).map(|r| data(r, len)).collect();
            let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
            let mut want = vec![0.0; len];
            tree::tree_sum(&refs, &mut want).expect("lengths");
            for (r, got) in run_world(world, len, bucket).iter().enumerate() {
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "W={world} len={len} bucket={bucket} rank {r}");
            }
        }
    }
}

#[test]
fn any_world_size_equals_one_rank_summing_every_micro_batch_bit_for_bit() {
    // M = W · per micro-batches; rank r sums its aligned block, the collective the rest. The
    // reference is W = 1: one tree over all M leaves (padded to the next power of two).
    for (world, per) in [
        (3usize, 1usize),
        (3, 2),
        (5, 1),
        (5, 4),
        (6, 2),
        (7, 1),
        (12, 1),
    ] {
        let m = world * per;
        for (len, bucket) in [(1usize, 1usize), (5, 5), (13, 13), (1000, 1000), (1000, 77)] {
            let micro: Vec<Vec<f32>> = (0..m).map(|i| data(i + 31, len)).collect();
            let refs: Vec<&[f32]> = micro.iter().map(|v| v.as_slice()).collect();
            let mut want = vec![0.0; len];
            tree::tree_sum(&refs, &mut want).expect("lengths");
            let inputs: Vec<Vec<f32>> = refs
                .chunks(per)
                .map(|block| {
                    let mut s = vec![0.0; len];
                    tree::tree_sum(block, &mut s).expect("lengths");
                    s
                })
                .collect();
            for (r, got) in run_inputs(inputs, bucket).iter().enumerate() {
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "W={world} M={m} len={len} bucket={bucket} rank {r}");
            }
        }
        // The data distinguishes orders: a right-to-left sum over the ranks differs.
        let len = 1000;
        let sums: Vec<Vec<f32>> = (0..world).map(|r| data(r + 31, len)).collect();
        let seq: Vec<f32> = (0..len)
            .map(|i| sums.iter().rev().fold(0.0f32, |a, s| s[i] + a))
            .collect();
        let got = &run_inputs(sums, len)[0];
        assert!(
            seq.iter().zip(got).any(|(a, b)| a.to_bits() != b.to_bits()),
            "W={world}: test data must distinguish summation orders"
        );
    }
}

#[test]
fn non_power_of_two_world_is_refused_by_recursive_halving_only() {
    assert!(matches!(
        check_world(0, 3),
        Err(CollectiveError::World { world: 3, .. })
    ));
    assert!(check_world(4, 4).is_err());
    assert_eq!(check_world(3, 4).ok(), Some(2));
}

#[test]
fn tags_round_trip() {
    let t = Tag {
        seq: 123456789,
        phase: Phase::AllGather,
        round: 5,
        bucket: 4000,
    };
    assert_eq!(Tag::from_words(t.to_words()), Some(t));
    assert_eq!(Tag::from_words([0, 7 << 40]), None);
}
