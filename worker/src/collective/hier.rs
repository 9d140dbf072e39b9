//! The hierarchical link: ranks ordered host-major, the tree levels whose partners share a
//! host over iceoryx2, the rest across hosts over zenoh.
//!
//! Every rank knows the host of every rank of the group ([`HierLink::with_session`] takes
//! them as host indices, [`HierLink::connect_with`] the uniform layout of `L` ranks per
//! host). At partner distance `d` rank `r` meets `r ⊕ d`: when both sit on one host that
//! level runs over iceoryx2 (one group per host, `{group}-h{host}`, global ranks), otherwise
//! over zenoh. With `L` ranks per host (a power of two) the first `log2 L` levels are inside a
//! host; uneven layouts work too, level by level. For a world size that is not a power of two
//! every rank is a partner ([`super::direct`]) and each pair takes its host's transport. The tree is the same whichever transport
//! carries a level, so the bits equal one transport's. This module must not choose the
//! layout: the coordinator assigns ranks.

use std::time::Duration;

use super::iceoryx2::{IceLink, IceOptions};
use super::zenoh::{ZenohLink, ZenohOptions};
use super::{check_rank, partners, CollectiveError, Exchanged, Link, RecvOp, Tag, Until};

/// A link whose same-host levels use iceoryx2 and whose cross-host levels use zenoh.
#[derive(Debug)]
pub struct HierLink {
    rank: usize,
    /// The host index of every rank.
    hosts: Vec<usize>,
    local: Option<IceLink>,
    remote: Option<ZenohLink>,
}

/// This rank's partners split by transport: (same host, other hosts).
fn split_partners(rank: usize, hosts: &[usize]) -> (Vec<usize>, Vec<usize>) {
    partners(rank, hosts.len())
        .into_iter()
        .partition(|&p| hosts[p] == hosts[rank])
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
        check_rank(rank, world)?;
        if local_world == 0 || !world.is_multiple_of(local_world) {
            return Err(CollectiveError::World {
                world,
                rank,
                reason: "the ranks per host must divide the ranks in all",
            });
        }
        let hosts: Vec<usize> = (0..world).map(|r| r / local_world).collect();
        let (same, other) = split_partners(rank, &hosts);
        let local = Self::connect_local(group, rank, &hosts, &same, max_len, ice, setup_timeout)?;
        let remote = if other.is_empty() {
            None
        } else {
            Some(ZenohLink::connect(
                group,
                rank,
                &other,
                zenoh,
                setup_timeout,
            )?)
        };
        Ok(Self {
            rank,
            hosts,
            local,
            remote,
        })
    }

    /// Connects global `rank` of a group whose rank `r` runs on host `hosts[r]` (host-major:
    /// same-host ranks are neighbours): same-host partners over iceoryx2 (services named after
    /// `group`), the others over zenoh on `session` under `prefix` (the worker's own session,
    /// in peer or client mode). `hosts.len()` is the world size.
    pub fn with_session(
        group: &str,
        session: ::zenoh::Session,
        prefix: &str,
        rank: usize,
        hosts: &[usize],
        max_len: usize,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        check_rank(rank, hosts.len())?;
        let (same, other) = split_partners(rank, hosts);
        let local = Self::connect_local(
            group,
            rank,
            hosts,
            &same,
            max_len,
            &IceOptions::default(),
            setup_timeout,
        )?;
        let remote = if other.is_empty() {
            None
        } else {
            Some(ZenohLink::with_session(
                session,
                prefix,
                rank,
                &other,
                setup_timeout,
            )?)
        };
        Ok(Self {
            rank,
            hosts: hosts.to_vec(),
            local,
            remote,
        })
    }

    /// The iceoryx2 link of this rank's host group, if it has same-host partners.
    fn connect_local(
        group: &str,
        rank: usize,
        hosts: &[usize],
        same: &[usize],
        max_len: usize,
        ice: &IceOptions,
        setup_timeout: Duration,
    ) -> Result<Option<IceLink>, CollectiveError> {
        if same.is_empty() {
            return Ok(None);
        }
        let g = format!("{group}-h{}", hosts[rank]);
        IceLink::connect_partners(&g, rank, hosts.len(), same, max_len, ice, setup_timeout)
            .map(Some)
    }

    /// Records the arrival delays of cross-host messages into `delays` (see
    /// [`super::delays`]; same-host ones cross no link).
    pub fn set_delays(&mut self, delays: std::sync::Arc<super::delays::SendDelays>) {
        if let Some(r) = self.remote.as_mut() {
            r.set_delays(delays);
        }
    }

    /// How many of this rank's partners share its host, and how many do not.
    pub fn partner_counts(&self) -> (usize, usize) {
        let (same, other) = split_partners(self.rank, &self.hosts);
        (same.len(), other.len())
    }

    fn route(&mut self, peer: usize) -> Result<(&mut dyn Link, usize), CollectiveError> {
        let same_host = self.hosts.get(peer) == self.hosts.get(self.rank);
        let missing = CollectiveError::World {
            world: self.hosts.len(),
            rank: peer,
            reason: "no link to this partner",
        };
        let link: &mut dyn Link = if same_host {
            self.local.as_mut().ok_or(missing)?
        } else {
            self.remote.as_mut().ok_or(missing)?
        };
        Ok((link, peer))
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
    }
}
