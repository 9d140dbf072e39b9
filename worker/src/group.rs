//! How a rank reaches its group: the host layout of a [`RunStage`]'s peers and the
//! collective that fits it — W = 1: [`Local`]; every rank on one host: iceoryx2; ranks on
//! several hosts: [`HierLink`] (the levels whose partners share a host over iceoryx2, the rest
//! over the worker's zenoh session, in peer mode directly between hosts, in client mode
//! through the router). The tree is the same whichever transport carries a level, so the bits
//! do not depend on how the ranks are spread. It must not decide membership: the coordinator
//! orders ranks host-major.

use joyra_wire::{Peer, RunError, RunStage};

/// How long a rank waits for its partners to appear when the collective is set up.
pub const SETUP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

use crate::collective::delays::SendDelays;
use crate::collective::hier::HierLink;
use crate::collective::iceoryx2::IceLink;
use crate::collective::{Collective, CollectiveError, Local, RecursiveHalving};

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
    /// Where the cross-host links record their messages' arrival delays (the rank loop takes
    /// them each step, for the straggler report).
    pub delays: std::sync::Arc<SendDelays>,
}

/// The host index of every peer, in rank order: a new index wherever the host name changes.
/// Errors when a host's ranks are not neighbours (the coordinator orders ranks host-major).
pub fn host_indices(peers: &[Peer]) -> Result<Vec<usize>, RunError> {
    let mut out: Vec<usize> = Vec::with_capacity(peers.len());
    for (r, p) in peers.iter().enumerate() {
        let index = match r {
            0 => 0,
            _ if p.host == peers[r - 1].host => out[r - 1],
            _ => out[r - 1] + 1,
        };
        if peers[..r].iter().any(|q| q.host == p.host) && index != out[r - 1] {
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
    let mut link = HierLink::with_session(
        &plan.group,
        session,
        &plan.prefix,
        rank,
        &plan.hosts,
        plan.n_params,
        SETUP_TIMEOUT,
    )?;
    link.set_delays(plan.delays.clone());
    let (same, other) = link.partner_counts();
    tracing::info!(
        rank,
        world,
        host = plan.hosts[rank],
        iceoryx2_partners = same,
        zenoh_partners = other,
        "hierarchical all-reduce"
    );
    Ok(Box::new(RecursiveHalving::new(link, rank, world)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peers(hosts: &[&str]) -> Vec<Peer> {
        hosts
            .iter()
            .enumerate()
            .map(|(r, h)| Peer {
                rank: r as u32,
                worker: format!("w{r}"),
                host: h.to_string(),
            })
            .collect()
    }

    #[test]
    fn host_major_ranks_get_one_index_per_host() {
        let got = host_indices(&peers(&["a", "a", "b", "b"])).expect("host-major");
        assert_eq!(got, vec![0, 0, 1, 1]);
        let got = host_indices(&peers(&["a", "b", "b", "c"])).expect("uneven");
        assert_eq!(got, vec![0, 1, 1, 2]);
        assert_eq!(host_indices(&peers(&["x"])).expect("one"), vec![0]);
    }

    #[test]
    fn a_host_split_across_the_rank_order_is_refused_naming_it() {
        match host_indices(&peers(&["a", "b", "a", "b"])) {
            Err(RunError::Fatal(m)) => assert!(m.contains("host a") && m.contains("rank 2"), "{m}"),
            other => panic!("{other:?}"),
        }
    }
}
