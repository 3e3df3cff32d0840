//! A chaos TCP proxy: forwards the zenoh TCP link of one or more agents to the server's
//! router and, on command, delays, stalls or cuts it.
//!
//! Zenoh over TCP is a byte stream with zenoh's own framing, so this proxy never drops,
//! duplicates or reorders *bytes* (that would corrupt the frames, not model a network): it
//! moves whole read buffers, in order, and its faults are those a route can have:
//!
//! - [`Mode::Pass`]: forward at once.
//! - [`Mode::Delay`]: forward each buffer `base + U(0, jitter)` after it was read (seeded per
//!   connection). Buffers keep their order, so the jitter only spaces them out; one buffer is
//!   in flight per direction, which caps throughput at one buffer (≤ 16 KiB) per delay — far
//!   above a robot's ~10 KiB/s.
//! - [`Mode::Stall`]: a black hole. Nothing is read or written, new connections are accepted
//!   and held without a connection upstream; what was written stays in the kernel's socket
//!   buffers, as in a real partition where TCP keeps retransmitting. Zenoh's lease
//!   (`agent::shell::ZENOH_LEASE_MS`) closes the session if it lasts long enough; when the
//!   mode changes back, held connections go on as if the route had come back.
//! - [`Mode::Cut`]: every connection is closed at once and new ones are closed as soon as they
//!   are accepted (a link that is down and says so).
//!
//! The mode is a `tokio::sync::watch` that every connection's pumps select on, so a change
//! takes effect immediately, also in the middle of a blocking read.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// What the proxy does to its connections. See the [module docs](self).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// Forward at once.
    Pass,
    /// Forward each buffer this much later.
    Delay {
        /// Fixed part.
        base: Duration,
        /// Uniform extra delay in `[0, jitter]`.
        jitter: Duration,
    },
    /// Hold everything (a black hole that TCP would retry through).
    Stall,
    /// Close everything and refuse new connections.
    Cut,
}

/// Counters of a [`ChaosProxy`].
#[derive(Debug, Default)]
pub struct ProxyStats {
    /// Connections accepted and forwarded.
    pub connections: AtomicU64,
    /// Connections closed at once because the link was cut.
    pub refused: AtomicU64,
    /// Bytes forwarded agent → server.
    pub bytes_up: AtomicU64,
    /// Bytes forwarded server → agent.
    pub bytes_down: AtomicU64,
}

/// A running proxy; dropping it stops accepting (open connections end with their peers).
#[derive(Debug)]
pub struct ChaosProxy {
    addr: SocketAddr,
    mode: watch::Sender<Mode>,
    stats: Arc<ProxyStats>,
    accept: JoinHandle<()>,
}

impl Drop for ChaosProxy {
    fn drop(&mut self) {
        self.accept.abort();
        // Closes every connection: their pumps see the sender gone.
        self.mode.send_replace(Mode::Cut);
    }
}

impl ChaosProxy {
    /// Listens on `listen` (port 0: any free port) and forwards to `upstream`; connection
    /// `i` draws its delay jitter from a ChaCha8 stream seeded with `seed + i`.
    pub async fn start(listen: SocketAddr, upstream: SocketAddr, seed: u64) -> std::io::Result<Self> {
        let listener = TcpListener::bind(listen).await?;
        let addr = listener.local_addr()?;
        let (mode, watcher) = watch::channel(Mode::Pass);
        let stats = Arc::new(ProxyStats::default());
        let accept_stats = stats.clone();
        let accept = tokio::spawn(async move {
            let mut index = 0;
            loop {
                let client = match listener.accept().await {
                    Ok((client, _)) => client,
                    // Out of file descriptors or the like: try again shortly.
                    Err(_) => {
                        tokio::time::sleep(Duration::from_millis(10)).await;
                        continue;
                    }
                };
                if *watcher.borrow() == Mode::Cut {
                    accept_stats.refused.fetch_add(1, Ordering::Relaxed);
                    drop(client);
                    continue;
                }
                accept_stats.connections.fetch_add(1, Ordering::Relaxed);
                let rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(index));
                index += 1;
                tokio::spawn(connection(client, upstream, watcher.clone(), accept_stats.clone(), rng));
            }
        });
        Ok(Self { addr, mode, stats, accept })
    }

    /// The address agents connect to.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The zenoh endpoint agents connect to.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.addr)
    }

    /// Switches every connection to `mode`.
    pub fn set(&self, mode: Mode) {
        tracing::info!(addr = %self.addr, ?mode, "chaos proxy");
        self.mode.send_replace(mode);
    }

    /// The counters.
    pub fn stats(&self) -> &ProxyStats {
        &self.stats
    }
}

/// Waits until the mode is not `Stall`; `false` if it is (or became) `Cut` or the proxy is gone.
async fn wait_while_stalled(mode: &mut watch::Receiver<Mode>) -> bool {
    loop {
        let current = *mode.borrow_and_update();
        match current {
            Mode::Cut => return false,
            Mode::Stall => {}
            Mode::Pass | Mode::Delay { .. } => return true,
        }
        if mode.changed().await.is_err() {
            return false;
        }
    }
}

/// One proxied connection: connects upstream once the route is up, then pumps both ways
/// until either side closes or the link is cut.
async fn connection(
    client: TcpStream,
    upstream: SocketAddr,
    mut mode: watch::Receiver<Mode>,
    stats: Arc<ProxyStats>,
    rng: ChaCha8Rng,
) {
    if !wait_while_stalled(&mut mode).await {
        return;
    }
    let server = tokio::select! {
        server = TcpStream::connect(upstream) => match server {
            Ok(server) => server,
            Err(e) => {
                tracing::debug!(%upstream, "chaos proxy: upstream connect failed: {e}");
                return;
            }
        },
        _ = wait_for_cut(mode.clone()) => return,
    };
    let _ = (client.set_nodelay(true), server.set_nodelay(true));
    let (client_read, client_write) = client.into_split();
    let (server_read, server_write) = server.into_split();
    let mut up_rng = rng.clone();
    up_rng.set_stream(1);
    let up = pump(client_read, server_write, mode.clone(), stats.clone(), true, up_rng);
    let down = pump(server_read, client_write, mode, stats, false, rng);
    // Either direction ending ends the connection: zenoh links are not half-closed.
    tokio::select! {
        () = up => {}
        () = down => {}
    }
}

/// Resolves when the mode becomes `Cut` or the proxy is dropped.
async fn wait_for_cut(mut mode: watch::Receiver<Mode>) {
    loop {
        // Read, then release the borrow before awaiting (it holds the watch's lock).
        let cut = *mode.borrow_and_update() == Mode::Cut;
        if cut || mode.changed().await.is_err() {
            return;
        }
    }
}

/// Forwards `from` to `to` under the current mode.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    mut mode: watch::Receiver<Mode>,
    stats: Arc<ProxyStats>,
    up: bool,
    mut rng: ChaCha8Rng,
) {
    let mut buffer = vec![0u8; 16 * 1024];
    loop {
        if !wait_while_stalled(&mut mode).await {
            return;
        }
        let read = tokio::select! {
            read = from.read(&mut buffer) => read,
            // A mode change interrupts the read: a stall stops reading, a cut closes.
            changed = mode.changed() => {
                if changed.is_err() {
                    return;
                }
                continue;
            }
        };
        let n = match read {
            Ok(0) | Err(_) => return,
            Ok(n) => n,
        };
        let current = *mode.borrow();
        match current {
            Mode::Delay { base, jitter } => {
                let extra = jitter.mul_f64(rng.random::<f64>());
                tokio::time::sleep(base + extra).await;
            }
            // A buffer read just before a stall or cut is held or dropped with the link.
            Mode::Stall => {
                if !wait_while_stalled(&mut mode).await {
                    return;
                }
            }
            Mode::Cut => return,
            Mode::Pass => {}
        }
        if to.write_all(&buffer[..n]).await.is_err() {
            return;
        }
        let counter = if up { &stats.bytes_up } else { &stats.bytes_down };
        counter.fetch_add(n as u64, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    /// An echo server on loopback; returns its address.
    async fn echo() -> SocketAddr {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move {
            while let Ok((mut socket, _)) = listener.accept().await {
                tokio::spawn(async move {
                    let mut buffer = [0u8; 1024];
                    while let Ok(n) = socket.read(&mut buffer).await {
                        if n == 0 || socket.write_all(&buffer[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        });
        addr
    }

    async fn round_trip(stream: &mut TcpStream, byte: u8) -> std::io::Result<u8> {
        stream.write_all(&[byte]).await?;
        let mut reply = [0u8; 1];
        stream.read_exact(&mut reply).await?;
        Ok(reply[0])
    }

    #[tokio::test]
    async fn pass_delay_stall_and_cut() {
        let proxy = ChaosProxy::start("127.0.0.1:0".parse().unwrap(), echo().await, 1).await.unwrap();
        let mut stream = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut stream, 7).await.unwrap(), 7);

        proxy.set(Mode::Delay { base: Duration::from_millis(100), jitter: Duration::from_millis(20) });
        let started = Instant::now();
        assert_eq!(round_trip(&mut stream, 8).await.unwrap(), 8);
        // Two crossings of the proxy, each delayed 100–120 ms.
        let elapsed = started.elapsed();
        assert!(elapsed >= Duration::from_millis(200), "{elapsed:?}");

        // A stall holds the bytes; they arrive after it ends.
        proxy.set(Mode::Stall);
        stream.write_all(&[9]).await.unwrap();
        let mut reply = [0u8; 1];
        let held = tokio::time::timeout(Duration::from_millis(300), stream.read_exact(&mut reply)).await;
        assert!(held.is_err(), "bytes crossed a stalled proxy");
        proxy.set(Mode::Pass);
        tokio::time::timeout(Duration::from_secs(5), stream.read_exact(&mut reply)).await.unwrap().unwrap();
        assert_eq!(reply[0], 9);

        // A cut closes the connection and refuses new ones until the link is back.
        proxy.set(Mode::Cut);
        let mut closed = [0u8; 1];
        let read = tokio::time::timeout(Duration::from_secs(5), stream.read(&mut closed)).await.unwrap();
        assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
        let mut refused = TcpStream::connect(proxy.addr()).await.unwrap();
        let read = tokio::time::timeout(Duration::from_secs(5), refused.read(&mut closed)).await.unwrap();
        assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
        assert_eq!(proxy.stats().refused.load(Ordering::Relaxed), 1);
        proxy.set(Mode::Pass);
        let mut again = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut again, 10).await.unwrap(), 10);
        assert!(proxy.stats().bytes_up.load(Ordering::Relaxed) >= 4);
    }
}
