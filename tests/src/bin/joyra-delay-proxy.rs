//! A TCP proxy that delays every byte by a fixed time in each direction: a high-latency
//! link between two simulated hosts (this kernel has no `netem`).
//!
//! `joyra-delay-proxy LISTEN UPSTREAM DELAY_MS` accepts on `LISTEN` (`ip:port`), connects
//! each accepted client to `UPSTREAM` and forwards both ways; what is read at instant t is
//! written at t + DELAY_MS, in order, so the bandwidth is kept and only the latency grows.
//! It prints `listening` once ready and runs until killed. For the host tests only.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::mpsc;
use std::time::{Duration, Instant};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, listen, upstream, delay_ms] = args.as_slice() else {
        eprintln!("usage: joyra-delay-proxy LISTEN UPSTREAM DELAY_MS");
        std::process::exit(2);
    };
    let delay = Duration::from_millis(delay_ms.parse().unwrap_or_else(|e| {
        eprintln!("DELAY_MS {delay_ms:?}: {e}");
        std::process::exit(2)
    }));
    let listener = TcpListener::bind(listen).unwrap_or_else(|e| {
        eprintln!("bind {listen}: {e}");
        std::process::exit(1)
    });
    println!("listening");
    for client in listener.incoming() {
        let client = match client {
            Ok(c) => c,
            Err(e) => {
                eprintln!("accept on {listen}: {e}");
                continue;
            }
        };
        let server = match TcpStream::connect(upstream) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("connect to {upstream}: {e}");
                continue;
            }
        };
        for (from, to) in [
            (client.try_clone(), server.try_clone()),
            (server.try_clone(), client.try_clone()),
        ] {
            match (from, to) {
                (Ok(from), Ok(to)) => pipe(from, to, delay),
                (Err(e), _) | (_, Err(e)) => eprintln!("clone a socket: {e}"),
            }
        }
    }
}

/// Forwards `from` to `to`, each chunk `delay` after it was read: a reader thread stamps
/// the chunks, a writer thread sleeps until each is due.
fn pipe(mut from: TcpStream, mut to: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if tx
                        .send((Instant::now() + delay, buf[..n].to_vec()))
                        .is_err()
                    {
                        break;
                    }
                }
            }
        }
    });
    std::thread::spawn(move || {
        for (due, chunk) in rx {
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            if to.write_all(&chunk).is_err() {
                break;
            }
        }
        let _ = to.shutdown(Shutdown::Write);
    });
}
