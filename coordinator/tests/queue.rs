//! The job queue between real processes: two jobs run at once on disjoint workers; later
//! ones wait, in priority order and first come first served within a priority, saying why
//! in `joyra job status`, and run when a worker frees; a job that cannot be placed (more workers
//! than the cluster has) fails at its queue timeout with the reason; `logs --follow` streams
//! a job's journal until it ends.

mod common;

use std::time::Duration;

use common::World;
use joyra_wire::JobState;

#[test]
fn two_jobs_share_the_cluster_the_rest_wait_in_order_and_the_unplaceable_times_out() {
    let mut w = World::new("queue");
    w.coordinator();
    w.worker("w0", 100);
    w.worker("w1", 100);
    w.wait_log("coordinator", "worker joined", 2, Duration::from_secs(60));
    let a = w.submit(&w.spec("qa", 1, 30, 1, 1));
    let b = w.submit(&w.spec("qb", 1, 30, 1, 1));
    let c = w.submit(&w.spec("qc", 1, 4, 1, 1));
    let urgent = w.spec("qe", 1, 4, 1, 1);
    let text = std::fs::read_to_string(&urgent).expect("spec");
    std::fs::write(
        &urgent,
        text.replace("[workers]\n", "[workers]\npriority = 5\n"),
    )
    .expect("write");
    let e = w.submit(&urgent);
    // Four workers wanted of a cluster of two, with a queue timeout.
    let big = w.spec("qd", 1, 4, 4, 4);
    let text = std::fs::read_to_string(&big).expect("spec");
    let text = text
        .replace("micro_batches = 2", "micro_batches = 4")
        .replace("[workers]\n", "[workers]\nqueue_timeout_ms = 2000\n");
    std::fs::write(&big, text).expect("write");
    let d = w.submit(&big);

    let sa = w.wait_for(&a, "qa running", Duration::from_secs(30), |s| {
        s.state == JobState::Running
    });
    let sb = w.wait_for(&b, "qb running", Duration::from_secs(30), |s| {
        s.state == JobState::Running
    });
    assert_eq!(sa.workers.len() + sb.workers.len(), 2);
    assert_ne!(sa.workers, sb.workers, "disjoint workers: {sa:?} {sb:?}");
    // The priority-5 job is first in the queue, the earlier priority-0 one second.
    let se = w.status(&e);
    let sc = w.status(&c);
    assert_eq!((se.state, sc.state), (JobState::Queued, JobState::Queued));
    assert!(
        se.message.starts_with("queued (1st of ") && se.message.contains("priority 5"),
        "{se:?}"
    );
    assert!(
        se.message
            .contains("needs 1 worker(s) at once, 0 idle of 2 alive"),
        "{se:?}"
    );
    assert!(sc.message.contains(&format!("behind {e},")), "{sc:?}");

    let sd = w.wait_for(&d, "qd's queue timeout", Duration::from_secs(30), |s| {
        s.state.is_terminal()
    });
    assert_eq!(sd.state, JobState::Failed, "{sd:?}");
    assert!(
        sd.message.starts_with("queue timeout: waited")
            && sd.message.contains("for 4 worker(s); 2 alive for it"),
        "{sd:?}"
    );

    // `logs --follow` streams qa's journal until it ends.
    let out = w.client(&["logs", &a, "--follow"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (text, said) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(text.contains("generation 1: ranks"), "{text}");
    assert!(said.contains(&format!("{a} succeeded")), "{said}");
    for job in [&a, &b, &e, &c] {
        let s = w.wait_for(job, "success", Duration::from_secs(60), |s| {
            s.state.is_terminal()
        });
        assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    }
    // The urgent one started before the earlier one of lower priority.
    let started = |job: &str| {
        let logs = w.logs(job);
        let line = logs
            .lines()
            .find(|l| l.contains("generation 1: ranks"))
            .unwrap_or_else(|| panic!("{job} never started:\n{logs}"))
            .to_string();
        line.split_whitespace()
            .next()
            .and_then(|t| t.parse::<u64>().ok())
            .expect("a time stamp")
    };
    assert!(started(&e) <= started(&c), "priority first");
}
