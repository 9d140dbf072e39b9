//! The hierarchical link: ranks ordered host-major, the first tree levels inside a host over
//! iceoryx2, the rest across hosts over zenoh.
//!
//! With `L` ranks per host (a power of two), rank `g` is local rank `g mod L` of host
//! `g / L`; its partners at distances `1 … L/2` share its host, those at `L, 2L, …` do not.
//! The tree is the same whichever transport carries a level, so the bits are the same as
//! with one transport. This module must not choose the layout: the coordinator assigns ranks.

use std::time::Duration;

use super::iceoryx2::{IceLink, IceOptions};
use super::zenoh::{ZenohLink, ZenohOptions};
use super::{check_world, CollectiveError, Exchanged, Link, RecvOp, Tag, Until};

/// A link whose same-host levels use iceoryx2 and whose cross-host levels use zenoh.
#[derive(Debug)]
pub struct HierLink {
    rank: usize,
    local_world: usize,
    local: Option<IceLink>,
    remote: Option<ZenohLink>,
}

impl HierLink {
    /// Connects global `rank` of `world`, with `local_world` ranks per host. `endpoints`
    /// gives every global rank's zenoh endpoint (only cross-host partners are connected).
    pub fn connect(
        group: &str,
        rank: usize,
        world: usize,
        local_world: usize,
        max_len: usize,
        zenoh: &ZenohOptions,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        Self::connect_with(
            group,
            rank,
            world,
            local_world,
            max_len,
            &IceOptions::default(),
            zenoh,
            setup_timeout,
        )
    }

    /// [`connect`](Self::connect) with explicit [`IceOptions`] for the same-host levels.
    #[allow(clippy::too_many_arguments)]
    pub fn connect_with(
        group: &str,
        rank: usize,
        world: usize,
        local_world: usize,
        max_len: usize,
        ice: &IceOptions,
        zenoh: &ZenohOptions,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        check_world(rank, world)?;
        check_world(0, local_world)?;
        if local_world > world {
            return Err(CollectiveError::World {
                world,
                rank,
                reason: "more ranks per host than ranks in all",
            });
        }
        let host = rank / local_world;
        let local = if local_world > 1 {
            let g = format!("{group}-h{host}");
            Some(IceLink::connect_with(
                &g,
                rank % local_world,
                local_world,
                max_len,
                ice,
                setup_timeout,
            )?)
        } else {
            None
        };
        let mut remote_partners = Vec::new();
        let mut d = local_world;
        while d < world {
            remote_partners.push(rank ^ d);
            d <<= 1;
        }
        let remote = if remote_partners.is_empty() {
            None
        } else {
            Some(ZenohLink::connect(
                group,
                rank,
                &remote_partners,
                zenoh,
                setup_timeout,
            )?)
        };
        Ok(Self {
            rank,
            local_world,
            local,
            remote,
        })
    }

    fn route(&mut self, peer: usize) -> Result<(&mut dyn Link, usize), CollectiveError> {
        let same_host = peer / self.local_world == self.rank / self.local_world;
        let missing = CollectiveError::World {
            world: self.local_world,
            rank: peer,
            reason: "no link to this partner",
        };
        if same_host {
            let l = self.local.as_mut().ok_or(missing)?;
            Ok((l, peer % self.local_world))
        } else {
            let l = self.remote.as_mut().ok_or(missing)?;
            Ok((l, peer))
        }
    }
}

impl Link for HierLink {
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
        let (link, p) = self.route(peer)?;
        link.send(p, tag, data)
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
        let (link, p) = self.route(peer)?;
        link.recv(p, tag, step, until, op, dst)
            .map_err(|e| global_peer(e, peer))
    }

    fn exchange(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
        data: &[f32],
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Exchanged, CollectiveError> {
        let (link, p) = self.route(peer)?;
        link.exchange(p, tag, step, until, data, op, dst)
            .map_err(|e| global_peer(e, peer))
    }
}

/// Renames the peer of a wait error to its global rank (the iceoryx2 link counts local ranks).
fn global_peer(e: CollectiveError, peer: usize) -> CollectiveError {
    match e {
        CollectiveError::Timeout {
            step,
            round,
            phase,
            waited_ms,
            ..
        } => CollectiveError::Timeout {
            peer,
            step,
            round,
            phase,
            waited_ms,
        },
        CollectiveError::Cancelled {
            step,
            round,
            phase,
            waited_ms,
            ..
        } => CollectiveError::Cancelled {
            peer,
            step,
            round,
            phase,
            waited_ms,
        },
        CollectiveError::PeerLost { step, detail, .. } => {
            CollectiveError::PeerLost { peer, step, detail }
        }
        other => other,
    }
}
