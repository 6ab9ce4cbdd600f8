//! A userspace TCP impairment proxy: delay and (TCP-level) loss between a Zenoh client and its
//! router, for the fault tests.
//!
//! `tc qdisc ... netem` is not available on the machines these tests run on (no `sch_netem`
//! module), so the impairment is emulated at the level of the TCP *stream*, not of packets:
//! what a TCP connection over a lossy, slow link looks like to the programs at its two ends.
//! Each direction of each connection is cut into segments of at most [`Impairment::segment`]
//! bytes (an Ethernet MSS by default). Every segment is held for the one-way delay of its
//! direction ([`Impairment::up`], [`Impairment::down`]); with probability [`Impairment::loss`] it is "lost" and held for one
//! more retransmission timeout ([`Impairment::rto`]), and each retransmission is lost again with
//! the same probability, the timeout doubling each time (TCP's exponential backoff), at most
//! [`Impairment::max_rounds`] times. Order is kept: a segment is never released before the one
//! in front of it, so one loss stalls everything behind it (head-of-line blocking), as in TCP.
//!
//! What this does not model: TCP's congestion window (a real flow at 20 % loss also loses
//! throughput, here only latency), fast retransmit (which can recover faster than a timeout
//! when more data follows), and losses of the handshake. The random draws are reproducible:
//! each direction of each connection gets its own `SplitMix64` stream from
//! [`Impairment::seed`], the connection's index and the direction.
//!
//! The proxy listens on 127.0.0.1 only and forwards to one upstream address.

use std::io::{Read as _, Write as _};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError, mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How the link is impaired.
#[derive(Clone, Copy, Debug)]
pub struct Impairment {
    /// Fixed one-way delay from the client to the upstream.
    pub up: Duration,
    /// Fixed one-way delay from the upstream to the client.
    pub down: Duration,
    /// Probability that a segment (and then each of its retransmissions) is lost.
    pub loss: f64,
    /// The first retransmission timeout; it doubles for each consecutive loss of one segment.
    pub rto: Duration,
    /// At most this many retransmissions of one segment are lost.
    pub max_rounds: u32,
    /// Segment size in bytes (a TCP MSS).
    pub segment: usize,
    /// Seed of the random draws.
    pub seed: u64,
}

impl Impairment {
    /// `up` and `down` delays, `loss` per segment both ways, TCP's 200 ms minimum
    /// retransmission timeout, at most 3 losses of one segment (a stall of at most
    /// 200 + 400 + 800 ms: a stream that carries data every few milliseconds recovers from
    /// later losses by fast retransmit, and a longer backoff means a dead link), 1448-byte
    /// segments.
    pub fn new(up: Duration, down: Duration, loss: f64, seed: u64) -> Self {
        Self {
            up,
            down,
            loss,
            rto: Duration::from_millis(200),
            max_rounds: 3,
            segment: 1448,
            seed,
        }
    }

    /// The extra hold of one segment: the sum of the retransmission timeouts it waited for.
    fn penalty(&self, rng: &mut SplitMix64) -> (u32, Duration) {
        let mut rounds = 0;
        let mut extra = Duration::ZERO;
        let mut rto = self.rto;
        while rounds < self.max_rounds && rng.next_f64() < self.loss {
            extra += rto;
            rto *= 2;
            rounds += 1;
        }
        (rounds, extra)
    }
}

/// Counters of one proxy, over all its connections and both directions.
#[derive(Debug, Default)]
pub struct Stats {
    pub connections: AtomicU64,
    pub bytes: AtomicU64,
    pub segments: AtomicU64,
    /// Segments that were lost at least once.
    pub lost_segments: AtomicU64,
    /// Lost transmissions (a segment lost twice counts twice).
    pub losses: AtomicU64,
    /// The longest time a segment was held beyond the fixed delay, retransmissions and
    /// head-of-line blocking together, in ms.
    pub max_stall_ms: AtomicU64,
}

/// The counters at one moment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StatsSnapshot {
    pub connections: u64,
    pub bytes: u64,
    pub segments: u64,
    pub lost_segments: u64,
    pub losses: u64,
    pub max_stall_ms: u64,
}

/// A running proxy; stops (and cuts every connection) when dropped.
pub struct ImpairProxy {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    stats: Arc<Stats>,
    streams: Arc<Mutex<Vec<TcpStream>>>,
    accept: Option<JoinHandle<()>>,
}

impl ImpairProxy {
    /// Listens on a free port of 127.0.0.1 and forwards every connection to `upstream` through
    /// `impairment`.
    pub fn start(upstream: SocketAddr, impairment: Impairment) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Stats::default());
        let streams = Arc::new(Mutex::new(Vec::new()));
        let accept = {
            let (stop, stats, streams) = (stop.clone(), stats.clone(), streams.clone());
            std::thread::Builder::new()
                .name("impair-accept".into())
                .spawn(move || {
                    accept_loop(&listener, upstream, impairment, &stop, &stats, &streams);
                })?
        };
        Ok(Self {
            addr,
            stop,
            stats,
            streams,
            accept: Some(accept),
        })
    }

    /// `tcp/127.0.0.1:PORT`: the endpoint to connect to instead of the upstream.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.addr)
    }

    pub fn stats(&self) -> StatsSnapshot {
        let s = &self.stats;
        StatsSnapshot {
            connections: s.connections.load(Ordering::Relaxed),
            bytes: s.bytes.load(Ordering::Relaxed),
            segments: s.segments.load(Ordering::Relaxed),
            lost_segments: s.lost_segments.load(Ordering::Relaxed),
            losses: s.losses.load(Ordering::Relaxed),
            max_stall_ms: s.max_stall_ms.load(Ordering::Relaxed),
        }
    }
}

impl Drop for ImpairProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for s in self
            .streams
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
        {
            let _ = s.shutdown(Shutdown::Both);
        }
        if let Some(accept) = self.accept.take() {
            let _ = accept.join();
        }
    }
}

fn accept_loop(
    listener: &TcpListener,
    upstream: SocketAddr,
    impairment: Impairment,
    stop: &AtomicBool,
    stats: &Arc<Stats>,
    streams: &Mutex<Vec<TcpStream>>,
) {
    let mut index = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let client = match listener.accept() {
            Ok((client, _)) => client,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
            Err(_) => break,
        };
        let Ok(server) = TcpStream::connect_timeout(&upstream, Duration::from_secs(2)) else {
            let _ = client.shutdown(Shutdown::Both);
            continue;
        };
        index += 1;
        stats.connections.fetch_add(1, Ordering::Relaxed);
        let clones = (|| {
            client.set_nonblocking(false)?;
            client.set_nodelay(true)?;
            server.set_nodelay(true)?;
            Ok::<_, std::io::Error>([
                client.try_clone()?,
                server.try_clone()?,
                client.try_clone()?,
                server.try_clone()?,
            ])
        })();
        let Ok([client_w, server_w, client_keep, server_keep]) = clones else {
            continue;
        };
        streams
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .extend([client_keep, server_keep]);
        let seed = impairment.seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let down = seed ^ 0xD1B5_4A32_D192_ED03;
        pipe(client, server_w, impairment, impairment.up, seed, stats);
        pipe(server, client_w, impairment, impairment.down, down, stats);
    }
}

/// One direction: a reader that stamps each segment with its release time, and a writer that
/// releases them in order.
fn pipe(
    mut from: TcpStream,
    mut to: TcpStream,
    imp: Impairment,
    delay: Duration,
    seed: u64,
    stats: &Arc<Stats>,
) {
    // Bounded: a writer far behind (a long stall) slows the reader, as a full TCP window would.
    let (tx, rx) = mpsc::sync_channel::<(Instant, Vec<u8>)>(16 * 1024);
    let reader_stats = Arc::clone(stats);
    let _ = std::thread::Builder::new()
        .name("impair-read".into())
        .spawn(move || {
            let stats = reader_stats;
            let mut rng = SplitMix64(seed);
            let mut buf = vec![0u8; 64 * 1024];
            let mut last_release = Instant::now();
            loop {
                let n = match from.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => n,
                };
                let now = Instant::now();
                stats.bytes.fetch_add(n as u64, Ordering::Relaxed);
                for chunk in buf[..n].chunks(imp.segment.max(1)) {
                    let (rounds, extra) = imp.penalty(&mut rng);
                    stats.segments.fetch_add(1, Ordering::Relaxed);
                    if rounds > 0 {
                        stats.lost_segments.fetch_add(1, Ordering::Relaxed);
                        stats.losses.fetch_add(u64::from(rounds), Ordering::Relaxed);
                    }
                    let release = (now + delay + extra).max(last_release);
                    last_release = release;
                    let stall = release.saturating_duration_since(now + delay);
                    stats
                        .max_stall_ms
                        .fetch_max(stall.as_millis() as u64, Ordering::Relaxed);
                    if tx.send((release, chunk.to_vec())).is_err() {
                        return;
                    }
                }
            }
        });
    let _ = std::thread::Builder::new()
        .name("impair-write".into())
        .spawn(move || {
            while let Ok((release, bytes)) = rx.recv() {
                let wait = release.saturating_duration_since(Instant::now());
                if !wait.is_zero() {
                    std::thread::sleep(wait);
                }
                if to.write_all(&bytes).is_err() {
                    break;
                }
            }
            let _ = to.shutdown(Shutdown::Write);
        });
}

/// `SplitMix64` (Steele, Lea, Flood 2014): a small, seeded, reproducible generator; statistical
/// quality is ample for drawing losses (and the fault tests' garbage bytes).
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn losses_come_at_the_configured_rate_with_backoff() {
        let imp = Impairment::new(Duration::ZERO, Duration::ZERO, 0.2, 7);
        let mut rng = SplitMix64(imp.seed);
        let n = 100_000;
        let mut lost = 0;
        let mut twice = 0;
        for _ in 0..n {
            let (rounds, extra) = imp.penalty(&mut rng);
            if rounds >= 1 {
                lost += 1;
            }
            if rounds >= 2 {
                twice += 1;
                assert!(extra >= Duration::from_millis(600), "{extra:?}");
            }
        }
        let rate = f64::from(lost) / f64::from(n);
        assert!((0.19..0.21).contains(&rate), "{rate}");
        let rate2 = f64::from(twice) / f64::from(n);
        assert!((0.035..0.045).contains(&rate2), "{rate2}");
    }

    #[test]
    fn bytes_arrive_in_order_and_late() {
        let upstream = TcpListener::bind("127.0.0.1:0").expect("bind");
        let up_addr = upstream.local_addr().expect("addr");
        let imp = Impairment::new(
            Duration::from_millis(100),
            Duration::from_millis(100),
            0.3,
            1,
        );
        let proxy = ImpairProxy::start(up_addr, imp).expect("proxy");
        let echo = std::thread::Builder::new()
            .name("echo".into())
            .spawn(move || {
                let (mut s, _) = upstream.accept().expect("accept");
                let mut buf = [0u8; 4096];
                loop {
                    match s.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => s.write_all(&buf[..n]).expect("echo"),
                    }
                }
            })
            .expect("spawn the echo thread");
        let mut client = TcpStream::connect(proxy.addr).expect("connect");
        let data: Vec<u8> = (0..20_000u32).map(|i| (i % 251) as u8).collect();
        let start = Instant::now();
        client.write_all(&data).expect("write");
        let mut back = vec![0u8; data.len()];
        client.read_exact(&mut back).expect("read back");
        assert_eq!(back, data);
        assert!(
            start.elapsed() >= Duration::from_millis(200),
            "{:?}",
            start.elapsed()
        );
        let stats = proxy.stats();
        assert!(stats.lost_segments > 0, "{stats:?}");
        drop(client);
        drop(proxy);
        echo.join().expect("echo thread");
    }
}
