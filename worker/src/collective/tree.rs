//! The fixed reduction tree: how micro-batch gradients are summed, inside a rank and across
//! ranks, so that the total has the same bits whatever the world size.
//!
//! The total over `M` leaves `g_0 … g_{M−1}` is the balanced binary tree whose left subtree
//! always holds the largest power of two of leaves that is smaller than the node's count
//! (for a power-of-two `M` this is the plain halving tree `((g0+g1)+(g2+g3))+…`). A rank that
//! owns a contiguous, power-of-two-aligned block of leaves computes that block's subtree here
//! ([`tree_sum`], [`TreeAccumulator`]); the collectives compute the levels above it. This module
//! must not communicate: it is the arithmetic both sides share.

use crate::collective::CollectiveError;

/// Sums equal-length leaves with the fixed tree into `out` (overwritten).
///
/// Errors when there is no leaf or when a leaf's length differs from `out`'s.
pub fn tree_sum(leaves: &[&[f32]], out: &mut [f32]) -> Result<(), CollectiveError> {
    let mut acc = TreeAccumulator::new(out.len());
    for leaf in leaves {
        acc.push(leaf)?;
    }
    acc.finish_into(out)
}

/// Streams leaves into the fixed tree, keeping only O(log M) partial sums alive.
///
/// It works like a binary counter: a new leaf is a subtree of size 1; two subtrees of the same
/// size merge (left + right) as soon as both exist. [`finish_into`](Self::finish_into) folds the
/// remaining subtrees right to left, which is the tree's rule for a non-power-of-two count.
#[derive(Debug)]
pub struct TreeAccumulator {
    len: usize,
    /// (number of leaves, partial sum) from the leftmost subtree to the rightmost.
    stack: Vec<(usize, Vec<f32>)>,
    /// Retired buffers reused for later leaves (no allocation in steady state).
    spare: Vec<Vec<f32>>,
    leaves: usize,
}

impl TreeAccumulator {
    /// An empty accumulator for leaves of `len` elements.
    pub fn new(len: usize) -> Self {
        Self {
            len,
            stack: Vec::new(),
            spare: Vec::new(),
            leaves: 0,
        }
    }

    /// The number of leaves pushed since the last finish.
    pub fn leaves(&self) -> usize {
        self.leaves
    }

    /// Adds the next leaf (the next micro-batch gradient, in micro-batch order).
    pub fn push(&mut self, leaf: &[f32]) -> Result<(), CollectiveError> {
        if leaf.len() != self.len {
            return Err(CollectiveError::Length {
                what: "tree leaf",
                index: self.leaves,
                expected: self.len,
                got: leaf.len(),
            });
        }
        let mut buf = self.spare.pop().unwrap_or_default();
        buf.clear();
        buf.extend_from_slice(leaf);
        self.leaves += 1;
        let mut node = (1usize, buf);
        while let Some((count, _)) = self.stack.last() {
            if *count != node.0 {
                break;
            }
            let (count, mut left) = self.stack.pop().expect("the loop saw a last element");
            add_assign(&mut left, &node.1);
            self.spare.push(node.1);
            node = (count * 2, left);
        }
        self.stack.push(node);
        Ok(())
    }

    /// Writes into `out` the total over `range` of the pushed leaves and one more, final leaf
    /// whose values on `range` are `last`: the bits [`push`](Self::push) of that leaf whole and
    /// [`finish_into`](Self::finish_into) give (the push merges equal subtrees left + right, the finish folds
    /// the rest right to left; every addition is per element). The tree is left as it was.
    pub fn finish_range(
        &self,
        range: std::ops::Range<usize>,
        last: &[f32],
        out: &mut [f32],
    ) -> Result<(), CollectiveError> {
        if range.end > self.len || range.start > range.end {
            return Err(CollectiveError::Length {
                what: "tree range end",
                index: self.leaves,
                expected: self.len,
                got: range.end,
            });
        }
        for (what, got) in [
            ("last leaf range", last.len()),
            ("tree range output", out.len()),
        ] {
            if got != range.len() {
                return Err(CollectiveError::Length {
                    what,
                    index: self.leaves,
                    expected: range.len(),
                    got,
                });
            }
        }
        out.copy_from_slice(last);
        // The push of the last leaf: merge with the rightmost subtrees of equal size.
        let mut count = 1usize;
        let mut top = self.stack.len();
        while top > 0 && self.stack[top - 1].0 == count {
            // left + right; addition commutes, so `+=` gives the same bits.
            add_assign(out, &self.stack[top - 1].1[range.clone()]);
            count *= 2;
            top -= 1;
        }
        // The finish: fold the remaining subtrees right to left (left + right).
        for (_, left) in self.stack[..top].iter().rev() {
            add_assign(out, &left[range.clone()]);
        }
        Ok(())
    }

    /// Forgets the pushed leaves (their buffers are kept for the next step).
    pub fn reset(&mut self) {
        while let Some((_, b)) = self.stack.pop() {
            self.spare.push(b);
        }
        self.leaves = 0;
    }

    /// Writes the total of all pushed leaves into `out` and resets for the next step.
    pub fn finish_into(&mut self, out: &mut [f32]) -> Result<(), CollectiveError> {
        if out.len() != self.len {
            return Err(CollectiveError::Length {
                what: "tree output",
                index: 0,
                expected: self.len,
                got: out.len(),
            });
        }
        let Some((_, mut right)) = self.stack.pop() else {
            return Err(CollectiveError::NoLeaves);
        };
        while let Some((_, mut left)) = self.stack.pop() {
            add_assign(&mut left, &right);
            self.spare.push(right);
            right = left;
        }
        out.copy_from_slice(&right);
        self.spare.push(right);
        self.leaves = 0;
        Ok(())
    }
}

/// `dst[i] = dst[i] + src[i]`: one level of the tree (addition commutes, so which side holds
/// the left subtree does not change the bits).
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += *s;
    }
}

/// Sums `slots.len() / seg` contiguous slots of `seg` elements with the fixed tree, in place:
/// the total lands in slot 0 (the others are clobbered). The same bits as [`tree_sum`] over
/// the slots in order: the left subtree of a node of `n` leaves holds the largest power of two
/// below `n` (the dyadic tree padded to the next power of two, its empty leaves left out).
pub fn fold_slots(slots: &mut [f32], seg: usize) {
    if seg == 0 {
        return;
    }
    fold_range(slots, seg, 0, slots.len() / seg);
}

fn fold_range(slots: &mut [f32], seg: usize, lo: usize, hi: usize) {
    let n = hi - lo;
    if n <= 1 {
        return;
    }
    let left = if n.is_power_of_two() {
        n / 2
    } else {
        1 << (usize::BITS - 1 - n.leading_zeros())
    };
    fold_range(slots, seg, lo, lo + left);
    fold_range(slots, seg, lo + left, hi);
    let (a, b) = slots.split_at_mut((lo + left) * seg);
    add_assign(&mut a[lo * seg..(lo + 1) * seg], &b[..seg]);
}

/// The element range a rank holds after `levels` rounds of recursive halving over `len`
/// elements, with partner distances 1, 2, 4, …: at each round the lower half goes to the
/// rank whose bit for that distance is 0.
pub fn segment(len: usize, rank: usize, levels: u32) -> std::ops::Range<usize> {
    let (mut lo, mut hi) = (0usize, len);
    for k in 0..levels {
        let mid = lo + (hi - lo) / 2;
        if rank & (1usize << k) == 0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    lo..hi
}

/// Deterministic synthetic gradient values spanning many binades (so that a different
/// summation order shows in the bits): leaf `index` of data set `seed`. For tests and
/// benchmarks of the collectives, in and across processes.
pub fn synthetic_leaf(seed: u64, index: u64, len: usize) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index.wrapping_mul(0xD1B5_4A32_D192_ED03))
        | 1;
    (0..len)
        .map(|_| {
            // xorshift64*
            state ^= state >> 12;
            state ^= state << 25;
            state ^= state >> 27;
            let h = state.wrapping_mul(0x2545_F491_4F6C_DD1D);
            let mant = (h >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
            mant * 2f32.powi(((h >> 8) % 24) as i32 - 12)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leaf(seed: u32, len: usize) -> Vec<f32> {
        // Values spanning many binades, so that the summation order shows in the bits.
        (0..len)
            .map(|i| {
                let h = (seed.wrapping_mul(2654435761) ^ (i as u32).wrapping_mul(40503))
                    .wrapping_mul(2246822519);
                let mant = (h >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
                mant * 2f32.powi(((h & 31) as i32) - 16)
            })
            .collect()
    }

    #[test]
    fn eight_leaves_follow_the_balanced_tree() {
        let leaves: Vec<Vec<f32>> = (0..8).map(|s| leaf(s, 257)).collect();
        let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
        let mut out = vec![0.0; 257];
        tree_sum(&refs, &mut out).expect("equal lengths");
        for i in 0..257 {
            let g = |m: usize| leaves[m][i];
            let want = ((g(0) + g(1)) + (g(2) + g(3))) + ((g(4) + g(5)) + (g(6) + g(7)));
            assert_eq!(out[i].to_bits(), want.to_bits(), "element {i}");
        }
        // The data is order-sensitive: a left-to-right sum differs somewhere.
        let differs = (0..257).any(|i| {
            let seq = (0..8).fold(0.0f32, |a, m| a + leaves[m][i]);
            seq.to_bits() != out[i].to_bits()
        });
        assert!(differs, "test data must distinguish summation orders");
    }

    #[test]
    fn six_leaves_put_the_largest_power_of_two_left() {
        let leaves: Vec<Vec<f32>> = (0..6).map(|s| leaf(s + 10, 64)).collect();
        let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
        let mut out = vec![0.0; 64];
        tree_sum(&refs, &mut out).expect("equal lengths");
        for i in 0..64 {
            let g = |m: usize| leaves[m][i];
            let want = ((g(0) + g(1)) + (g(2) + g(3))) + (g(4) + g(5));
            assert_eq!(out[i].to_bits(), want.to_bits());
        }
    }

    #[test]
    fn block_sums_compose_into_the_whole_tree() {
        let leaves: Vec<Vec<f32>> = (0..16).map(|s| leaf(s + 99, 33)).collect();
        let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
        let mut whole = vec![0.0; 33];
        tree_sum(&refs, &mut whole).expect("equal lengths");
        let mut blocks: Vec<Vec<f32>> = Vec::new();
        for b in 0..4 {
            let mut s = vec![0.0; 33];
            tree_sum(&refs[b * 4..(b + 1) * 4], &mut s).expect("equal lengths");
            blocks.push(s);
        }
        let block_refs: Vec<&[f32]> = blocks.iter().map(|v| v.as_slice()).collect();
        let mut composed = vec![0.0; 33];
        tree_sum(&block_refs, &mut composed).expect("equal lengths");
        assert_eq!(
            whole.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            composed.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn folded_slots_equal_the_streamed_tree_for_every_count() {
        for count in 1..=17usize {
            let leaves: Vec<Vec<f32>> = (0..count).map(|s| leaf(s as u32 + 40, 29)).collect();
            let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
            let mut want = vec![0.0; 29];
            tree_sum(&refs, &mut want).expect("equal lengths");
            let mut slots: Vec<f32> = leaves.concat();
            fold_slots(&mut slots, 29);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&slots[..29]), bits(&want), "count {count}");
        }
    }

    #[test]
    fn aligned_power_of_two_blocks_compose_for_any_block_count() {
        // M = W · 2^k leaves: the tree over M equals the tree over the W block sums.
        for (w, per) in [(3usize, 1usize), (3, 4), (5, 2), (6, 2), (6, 1), (7, 8)] {
            let m = w * per;
            let leaves: Vec<Vec<f32>> = (0..m).map(|s| leaf(s as u32 + 7, 19)).collect();
            let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
            let mut whole = vec![0.0; 19];
            tree_sum(&refs, &mut whole).expect("equal lengths");
            let blocks: Vec<Vec<f32>> = refs
                .chunks(per)
                .map(|b| {
                    let mut s = vec![0.0; 19];
                    tree_sum(b, &mut s).expect("equal lengths");
                    s
                })
                .collect();
            let mut slots = blocks.concat();
            fold_slots(&mut slots, 19);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&slots[..19]), bits(&whole), "W={w} M={m}");
        }
    }

    #[test]
    fn wrong_lengths_and_no_leaves_are_errors() {
        let mut acc = TreeAccumulator::new(4);
        assert!(matches!(
            acc.push(&[1.0; 3]),
            Err(CollectiveError::Length { index: 0, .. })
        ));
        let mut out = [0.0; 4];
        assert!(matches!(
            acc.finish_into(&mut out),
            Err(CollectiveError::NoLeaves)
        ));
    }

    #[test]
    fn segments_partition_the_buffer() {
        for levels in 0..4u32 {
            let w = 1usize << levels;
            let mut covered = [0u8; 37];
            for r in 0..w {
                for i in segment(37, r, levels) {
                    covered[i] += 1;
                }
            }
            assert!(covered.iter().all(|&c| c == 1), "W={w}");
        }
    }
}
