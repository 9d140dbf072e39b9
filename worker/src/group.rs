//! How a rank reaches its group: the host layout of a [`RunStage`]'s peers and the
//! collective that fits it — W = 1: [`Local`]; every rank on one host: iceoryx2; ranks on
//! several hosts: [`HierLink`] (the levels whose partners share a host over iceoryx2, the rest
//! over the worker's zenoh session, in peer mode directly between hosts, in client mode
//! through the router). The tree is the same whichever transport carries a level, so the bits
//! do not depend on how the ranks are spread. It must not decide membership: the coordinator
//! orders ranks host-major.

use joyra_wire::{RunError, RunStage};

use crate::collective::hier::HierLink;
use crate::collective::iceoryx2::IceLink;
use crate::collective::{Collective, CollectiveError, Local, RecursiveHalving};
use crate::runner::SETUP_TIMEOUT;

fn fatal(e: impl std::fmt::Display) -> RunError {
    RunError::Fatal(e.to_string())
}

/// A group name usable by iceoryx2 services: the job and generation, only safe characters.
pub fn ice_group(order: &RunStage) -> String {
    let job: String = order
        .job
        .0
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    format!("joyra_{job}_g{}", order.generation)
}

/// How a rank reaches its group: everything [`connect_collective`] needs, `Send`, so that the
/// communication thread can connect by itself.
#[derive(Clone)]
pub struct GroupPlan {
    /// The iceoryx2 group name ([`ice_group`]).
    pub group: String,
    /// This rank.
    pub rank: usize,
    /// The host index of every rank (host-major: equal indices are neighbours).
    pub hosts: Vec<usize>,
    /// The worker's zenoh session (cross-host levels).
    pub session: Option<zenoh::Session>,
    /// The group's zenoh key prefix (`Keys::collective(job, generation)`).
    pub prefix: String,
    /// The gradient's length, in elements.
    pub n_params: usize,
}

/// The host index of every peer, in rank order: a new index wherever the host name changes.
/// Errors when a host's ranks are not neighbours (the coordinator orders ranks host-major).
pub fn host_indices(order: &RunStage) -> Result<Vec<usize>, RunError> {
    let mut out: Vec<usize> = Vec::with_capacity(order.peers.len());
    for (r, p) in order.peers.iter().enumerate() {
        let index = match r {
            0 => 0,
            _ if p.host == order.peers[r - 1].host => out[r - 1],
            _ => out[r - 1] + 1,
        };
        if order.peers[..r]
            .iter()
            .zip(&out)
            .any(|(q, &i)| q.host == p.host && i != index)
        {
            return Err(fatal(format!(
                "ranks of host {} are not neighbours in the group (rank {r}): ranks must be \
                 ordered host-major",
                p.host
            )));
        }
        out.push(index);
    }
    Ok(out)
}

/// Connects the collective of `plan`: W = 1: [`Local`]; one host: iceoryx2; several hosts:
/// [`HierLink`] (same-host levels over iceoryx2, the others over the agent's zenoh session).
pub fn connect_collective(plan: &GroupPlan) -> Result<Box<dyn Collective>, CollectiveError> {
    let (rank, world) = (plan.rank, plan.hosts.len());
    if world <= 1 {
        return Ok(Box::new(Local));
    }
    if plan.hosts.iter().all(|&h| h == 0) {
        let link = IceLink::connect(&plan.group, rank, world, plan.n_params, SETUP_TIMEOUT)?;
        return Ok(Box::new(RecursiveHalving::new(link, rank, world)?));
    }
    let session = plan
        .session
        .clone()
        .ok_or_else(|| CollectiveError::Transport {
            transport: "zenoh",
            op: format!("connect rank {rank} of {world}"),
            detail: "ranks on several hosts need a zenoh session".into(),
        })?;
    let link = HierLink::with_session(
        &plan.group,
        session,
        &plan.prefix,
        rank,
        &plan.hosts,
        plan.n_params,
        SETUP_TIMEOUT,
    )?;
    let (same, other) = link.partner_counts();
    tracing::info!(
        rank,
        world,
        host = plan.hosts[rank],
        iceoryx2_levels = same,
        zenoh_levels = other,
        "hierarchical all-reduce"
    );
    Ok(Box::new(RecursiveHalving::new(link, rank, world)?))
}
