//! One collective peer process: connects a rank over a chosen transport, all-reduces
//! synthetic micro-batch gradients (or times all-reduces of given sizes) and writes what it
//! got. The multi-process tests and the `allreduce` benchmark start it through the
//! `joyra-allreduce-peer` binary; it must not be part of training.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::collective::iceoryx2::{IceLink, IceOptions};
use crate::collective::tree::{synthetic_leaf, TreeAccumulator};
use crate::collective::zenoh::{ZenohLink, ZenohOptions};
use crate::collective::{hier::HierLink, partners, Collective, CollectiveError, RecursiveHalving};

/// Which link carries the all-reduce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// iceoryx2 shared memory (all ranks on this host).
    Iceoryx2,
    /// zenoh over TCP.
    Zenoh,
    /// iceoryx2 inside groups of `--local-world` ranks, zenoh between them.
    Hier,
}

/// How one rank joins its group.
#[derive(Debug, Clone, clap::Args)]
pub struct GroupArgs {
    /// The transport.
    #[arg(long, value_enum)]
    pub transport: Transport,
    /// Group name: unique per group (it names shared-memory services and zenoh keys).
    #[arg(long)]
    pub group: String,
    /// This rank.
    #[arg(long)]
    pub rank: usize,
    /// Number of ranks (a power of two).
    #[arg(long)]
    pub world: usize,
    /// Ranks per host for `hier` (a power of two).
    #[arg(long, default_value_t = 1)]
    pub local_world: usize,
    /// zenoh: rank r listens on tcp/ADDR_r:(base_port + r).
    #[arg(long, default_value_t = 17447)]
    pub base_port: u16,
    /// zenoh: each rank's IP address, comma-separated, in rank order (default: all
    /// 127.0.0.1; other addresses put ranks on other hosts, e.g. simulated ones).
    #[arg(long, value_delimiter = ',')]
    pub addrs: Vec<String>,
    /// Largest buffer to be reduced, in f32 elements (sizes shared-memory segments).
    #[arg(long, default_value_t = 1 << 16)]
    pub max_len: usize,
    /// How long to wait for partners to appear, in milliseconds.
    #[arg(long, default_value_t = 20_000)]
    pub setup_timeout_ms: u64,
    /// Elements per piece of a round, iceoryx2 and zenoh (0: each link's default).
    #[arg(long, default_value_t = 0)]
    pub chunk_len: usize,
    /// iceoryx2: pieces sent ahead of those consumed (0: the library's default).
    #[arg(long, default_value_t = 0)]
    pub window: usize,
}

/// Connects `args.rank` and returns its collective (W = 1 gives [`crate::collective::Local`]).
pub fn connect(args: &GroupArgs) -> Result<Box<dyn Collective>, CollectiveError> {
    let setup = Duration::from_millis(args.setup_timeout_ms);
    if args.world == 1 {
        return Ok(Box::new(crate::collective::Local));
    }
    let zenoh = ZenohOptions {
        endpoints: (0..args.world)
            .map(|r| {
                let addr = args.addrs.get(r).map_or("127.0.0.1", String::as_str);
                format!("tcp/{addr}:{}", args.base_port as usize + r)
            })
            .collect(),
        lease_ms: 1000,
    };
    let mut ice = IceOptions::default();
    if args.chunk_len > 0 {
        ice.chunk_len = args.chunk_len;
    }
    if args.window > 0 {
        ice.window = args.window;
    }
    Ok(match args.transport {
        Transport::Iceoryx2 => {
            let l = IceLink::connect_with(
                &args.group,
                args.rank,
                args.world,
                args.max_len,
                &ice,
                setup,
            )?;
            Box::new(RecursiveHalving::new(l, args.rank, args.world)?)
        }
        Transport::Zenoh => {
            let ps = partners(args.rank, args.world);
            let mut l = ZenohLink::connect(&args.group, args.rank, &ps, &zenoh, setup)?;
            if args.chunk_len > 0 {
                l.set_piece_len(args.chunk_len);
            }
            Box::new(RecursiveHalving::new(l, args.rank, args.world)?)
        }
        Transport::Hier => {
            let l = HierLink::connect_with(
                &args.group,
                args.rank,
                args.world,
                args.local_world,
                args.max_len,
                &ice,
                &zenoh,
                setup,
            )?;
            Box::new(RecursiveHalving::new(l, args.rank, args.world)?)
        }
    })
}

/// The peer process's arguments.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "joyra-allreduce-peer",
    about = "One rank of a collective test or benchmark"
)]
pub struct PeerArgs {
    /// Group membership.
    #[command(flatten)]
    pub group_args: GroupArgs,
    /// Elements per gradient.
    #[arg(long, default_value_t = 1000)]
    pub len: usize,
    /// Micro-batches per global batch (a multiple of the world size).
    #[arg(long, default_value_t = 8)]
    pub micro: usize,
    /// Seed of the synthetic gradients.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Number of all-reduce calls (each with fresh data).
    #[arg(long, default_value_t = 2)]
    pub calls: u64,
    /// Bucket length in elements (0: one bucket).
    #[arg(long, default_value_t = 0)]
    pub bucket: usize,
    /// Deadline of each all-reduce, in milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub deadline_ms: u64,
    /// Print `ready` after connecting, then wait forever without taking part (to be killed).
    #[arg(long)]
    pub stall: bool,
    /// Benchmark instead: all-reduce buffers of these sizes in MiB (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub bench_mib: Vec<usize>,
    /// Timed iterations per benchmark size.
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Output: the reduced buffers (raw native-order f32, calls one after another), or in
    /// benchmark mode one JSON line per size (rank 0 only).
    #[arg(long)]
    pub out: PathBuf,
}

/// Untimed all-reduce calls before each benchmark size.
pub const WARMUP_CALLS: usize = 3;

/// Exit code for a [`CollectiveError::Timeout`].
pub const EXIT_TIMEOUT: i32 = 2;
/// Exit code for a [`CollectiveError::PeerLost`].
pub const EXIT_PEER_LOST: i32 = 3;

/// Why a peer failed.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    /// The collective failed.
    #[error(transparent)]
    Collective(#[from] CollectiveError),
    /// The arguments do not fit together.
    #[error("bad arguments: {0}")]
    Args(String),
    /// Writing the output file failed.
    #[error("write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

impl PeerError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            PeerError::Collective(CollectiveError::Timeout { .. }) => EXIT_TIMEOUT,
            PeerError::Collective(CollectiveError::PeerLost { .. }) => EXIT_PEER_LOST,
            _ => 1,
        }
    }
}

/// The leaf sum of `rank`: its contiguous block of the `micro` synthetic micro-batch
/// gradients of call `call`, summed with the fixed tree's lower levels.
pub fn rank_leaf(
    seed: u64,
    call: u64,
    micro: usize,
    rank: usize,
    world: usize,
    len: usize,
) -> Result<Vec<f32>, CollectiveError> {
    let per = micro / world;
    let mut acc = TreeAccumulator::new(len);
    for m in rank * per..(rank + 1) * per {
        acc.push(&synthetic_leaf(seed.wrapping_add(call), m as u64, len))?;
    }
    let mut out = vec![0.0; len];
    acc.finish_into(&mut out)?;
    Ok(out)
}

/// Runs one peer to completion.
pub fn run(args: &PeerArgs) -> Result<(), PeerError> {
    let g = &args.group_args;
    if g.world == 0
        || !args.micro.is_multiple_of(g.world)
        || !(args.micro / g.world).is_power_of_two()
    {
        return Err(PeerError::Args(format!(
            "--micro {} must be a power-of-two multiple of --world {}",
            args.micro, g.world
        )));
    }
    let mut coll = connect(g)?;
    let io = |source| PeerError::Io {
        path: args.out.clone(),
        source,
    };
    println!("ready");
    std::io::stdout().flush().map_err(io)?;
    if args.stall {
        loop {
            std::thread::sleep(Duration::from_secs(3600));
        }
    }
    let deadline = Duration::from_millis(args.deadline_ms);
    let mut file = std::fs::File::create(&args.out).map_err(io)?;
    if !args.bench_mib.is_empty() {
        for &mib in &args.bench_mib {
            let len = mib * (1 << 20) / 4;
            let mut buf = synthetic_leaf(args.seed, g.rank as u64, len);
            let mut times = Vec::with_capacity(args.iters);
            let mut wait = Vec::with_capacity(args.iters);
            // Warm-up calls fault in the shared-memory segments and socket buffers.
            for i in 0..args.iters + WARMUP_CALLS {
                // A one-element all-reduce lines the ranks up, so that the time of a call
                // is not the partner's lag at finishing the previous iteration's scaling.
                coll.all_reduce_sum(&mut [0.0], deadline)?;
                let t = Instant::now();
                let stats = coll.all_reduce_sum(&mut buf, deadline)?;
                if i >= WARMUP_CALLS {
                    times.push(t.elapsed().as_secs_f64());
                    wait.push(stats.wait.as_secs_f64());
                }
                // Keep values finite across repeated sums.
                for x in buf.iter_mut() {
                    *x *= 0.5;
                }
            }
            if g.rank == 0 {
                let line = serde_json::json!({"mib": mib, "seconds": times, "wait_seconds": wait});
                writeln!(file, "{line}").map_err(io)?;
            }
        }
        return Ok(());
    }
    for call in 0..args.calls {
        coll.set_step(call);
        let mut buf = rank_leaf(args.seed, call, args.micro, g.rank, g.world, args.len)?;
        if args.bucket > 0 {
            coll.all_reduce_sum_bucketed(&mut buf, args.bucket, deadline)?;
        } else {
            coll.all_reduce_sum(&mut buf, deadline)?;
        }
        file.write_all(bytemuck::cast_slice(&buf)).map_err(io)?;
    }
    Ok(())
}
