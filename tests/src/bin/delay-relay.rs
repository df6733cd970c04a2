//! A TCP relay that holds every byte for a fixed time in each direction: the slow-link fault
//! test's latency on kernels without netem's `delay` (tests/tests/faults.rs).
//!
//! `delay-relay LISTEN TARGET DELAY_MS`, e.g. `delay-relay 127.0.0.1:50051 10.233.0.1:50051 200`,
//! run inside the worker host's network namespace.

use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until};

/// Chunks in flight per direction: a link of 2 mbit holds far fewer in 200 ms.
const IN_FLIGHT: usize = 1024;

#[tokio::main]
async fn main() -> std::io::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, listen, target, delay_ms] = args.as_slice() else {
        eprintln!("usage: delay-relay LISTEN TARGET DELAY_MS");
        std::process::exit(2);
    };
    let Ok(delay_ms) = delay_ms.parse() else {
        eprintln!("DELAY_MS: a whole number of milliseconds, not {delay_ms:?}");
        std::process::exit(2);
    };
    let delay = Duration::from_millis(delay_ms);
    let listener = TcpListener::bind(listen).await?;
    loop {
        let (inbound, _) = listener.accept().await?;
        let target = target.clone();
        tokio::spawn(async move {
            // A refused connection closes the inbound one: the client retries as it would.
            if let Ok(outbound) = TcpStream::connect(&target).await {
                let (from_client, to_client) = inbound.into_split();
                let (from_target, to_target) = outbound.into_split();
                tokio::join!(
                    delayed(from_client, to_target, delay),
                    delayed(from_target, to_client, delay)
                );
            }
        });
    }
}

/// Copies `from` to `to`, each chunk written `delay` after it was read, in order.
async fn delayed(mut from: OwnedReadHalf, mut to: OwnedWriteHalf, delay: Duration) {
    let (tx, mut rx) = mpsc::channel::<(Instant, Vec<u8>)>(IN_FLIGHT);
    let read = async move {
        let mut buf = vec![0; 64 * 1024];
        while let Ok(n @ 1..) = from.read(&mut buf).await {
            if tx
                .send((Instant::now() + delay, buf[..n].to_vec()))
                .await
                .is_err()
            {
                break;
            }
        }
    };
    let write = async move {
        while let Some((due, bytes)) = rx.recv().await {
            sleep_until(due).await;
            if to.write_all(&bytes).await.is_err() {
                break;
            }
        }
        let _ = to.shutdown().await;
    };
    tokio::join!(read, write);
}
