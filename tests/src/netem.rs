//! A userspace `netem`: random loss and fixed delay of real IP packets between a network
//! namespace and the host, for the fault tests.
//!
//! The kernels these tests run on have no `netem` qdisc (no `sch_netem` module; of the
//! qdiscs only `htb` and `tbf`, no classifier, no `gact` action), so the impairment is done
//! where packets can still be reached: two TUN devices. One is moved into a namespace this
//! module creates (`10.78.S.2`, point-to-point to `10.78.S.1`), the other stays on the host
//! (`10.78.S.1`); this process holds both and forwards every IP packet between them, one
//! thread pair per direction: a reader that drops each packet with the loss probability and
//! queues the rest with their release time, and a writer that releases them after the fixed
//! delay of that direction, in order. What crosses is the kernel's own TCP, with its own
//! retransmission timeouts, fast retransmit and congestion window: unlike
//! [`crate::impair`], nothing about TCP is modelled here.
//!
//! What it does not do that `netem` does: jitter, reordering, duplication, corruption, a rate
//! limit; its queue holds at most [`QUEUE_PACKETS`] packets per direction (more are dropped
//! and counted). It needs root (`CAP_NET_ADMIN`) and `/dev/net/tun`; [`TunLink::create`]
//! says what is missing otherwise. Nothing it creates is reachable from outside the machine.

use std::fs::File;
use std::io::{Read as _, Write as _};
use std::os::fd::AsRawFd as _;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::impair::SplitMix64;

/// Packets one direction may hold in its delay line.
pub const QUEUE_PACKETS: usize = 8192;

/// Loss and delay of each direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PacketImpairment {
    /// Delay of packets from the namespace to the host.
    pub up: Duration,
    /// Delay of packets from the host to the namespace.
    pub down: Duration,
    /// Probability that a packet is dropped, each direction, each packet on its own.
    pub loss: f64,
    /// Seed of the loss draws (one stream per direction).
    pub seed: u64,
}

/// Packet counters, both directions together.
#[derive(Debug, Default)]
struct Counters {
    packets: AtomicU64,
    dropped: AtomicU64,
    overflow: AtomicU64,
    bytes: AtomicU64,
}

/// What crossed the link so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PacketStats {
    /// Packets read from either device.
    pub packets: u64,
    /// Of them, dropped by the loss draw.
    pub dropped: u64,
    /// Of them, dropped because the delay line was full.
    pub overflow: u64,
    /// Bytes of the packets delivered.
    pub bytes: u64,
}

/// A namespace linked to the host through the impaired TUN pair; removed on drop.
pub struct TunLink {
    namespace: String,
    /// The host's address on the link, `10.78.S.1`.
    pub host_ip: String,
    /// The namespace's address on the link, `10.78.S.2`.
    pub inner_ip: String,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
    threads: Vec<JoinHandle<()>>,
}

const IFF_TUN: libc::c_short = 0x0001;
const IFF_NO_PI: libc::c_short = 0x1000;
const TUNSETIFF: libc::c_ulong = 0x4004_54ca;

/// `struct ifreq` as `TUNSETIFF` reads it: the name, the flags, padding to 40 bytes.
#[repr(C)]
struct IfReq {
    name: [libc::c_char; libc::IFNAMSIZ],
    flags: libc::c_short,
    _pad: [u8; 22],
}

/// Opens a new TUN device (IP packets, no extra header) called `name`.
// One `ioctl`: std has no way to ask for a TUN device.
#[allow(unsafe_code)]
fn open_tun(name: &str) -> Result<File, String> {
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open("/dev/net/tun")
        .map_err(|e| format!("cannot open /dev/net/tun: {e}"))?;
    let mut req = IfReq {
        name: [0; libc::IFNAMSIZ],
        flags: IFF_TUN | IFF_NO_PI,
        _pad: [0; 22],
    };
    if name.len() >= libc::IFNAMSIZ {
        return Err(format!("interface name {name} is too long"));
    }
    for (slot, byte) in req.name.iter_mut().zip(name.bytes()) {
        *slot = byte as libc::c_char;
    }
    // SAFETY: `req` is a properly laid out `struct ifreq` that outlives the call, and the
    // descriptor is open.
    let rc = unsafe { libc::ioctl(file.as_raw_fd(), TUNSETIFF, &raw mut req) };
    if rc < 0 {
        return Err(format!(
            "TUNSETIFF {name}: {} (needs CAP_NET_ADMIN)",
            std::io::Error::last_os_error()
        ));
    }
    Ok(file)
}

/// Runs `ip ARGS`; the error names the command and what `ip` said.
pub fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `ip`: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`ip {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// A tag for names of interfaces and namespaces (this process and the time, 16 bits), and a
/// third octet `S` in 1..=250 such that no address of this machine starts with `PREFIX.S.`.
pub fn free_subnet(prefix: &str) -> Result<(u32, u32), String> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let tag = (std::process::id() ^ nanos) & 0xffff;
    let used = Command::new("ip")
        .args(["-o", "addr"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    let subnet = (0..250)
        .map(|i| 1 + (tag + i) % 250)
        .find(|n| !used.contains(&format!("{prefix}.{n}.")))
        .ok_or_else(|| format!("no free {prefix}.S.0 subnet"))?;
    Ok((tag, subnet))
}

/// Waits until `file` is readable, at most `timeout`.
// One `poll`: std has no timed read of a character device.
#[allow(unsafe_code)]
fn readable(file: &File, timeout: Duration) -> bool {
    let mut fds = libc::pollfd {
        fd: file.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = libc::c_int::try_from(timeout.as_millis()).unwrap_or(libc::c_int::MAX);
    // SAFETY: one valid `pollfd` for the duration of the call.
    let rc = unsafe { libc::poll(&raw mut fds, 1, ms) };
    rc > 0 && fds.revents & libc::POLLIN != 0
}

/// Reads packets from `from`, drops some, queues the rest for the writer.
fn reader(
    from: &File,
    delay: Duration,
    loss: f64,
    mut rng: SplitMix64,
    queue: &SyncSender<(Instant, Vec<u8>)>,
    stop: &AtomicBool,
    counters: &Counters,
) {
    let mut buf = vec![0u8; 65_536];
    let mut from = from;
    while !stop.load(Ordering::Relaxed) {
        if !readable(from, Duration::from_millis(50)) {
            continue;
        }
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => continue,
            Ok(n) => n,
        };
        counters.packets.fetch_add(1, Ordering::Relaxed);
        if rng.next_f64() < loss {
            counters.dropped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        match queue.try_send((Instant::now() + delay, buf[..n].to_vec())) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                counters.overflow.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}

/// Releases queued packets into `to` at their time.
fn writer(to: &File, queue: &Receiver<(Instant, Vec<u8>)>, stop: &AtomicBool, counters: &Counters) {
    let mut to = to;
    while !stop.load(Ordering::Relaxed) {
        let (at, packet) = match queue.recv_timeout(Duration::from_millis(50)) {
            Ok(p) => p,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        };
        std::thread::sleep(at.saturating_duration_since(Instant::now()));
        // A packet the kernel refuses (the device went down) is lost, as on a wire.
        if to.write_all(&packet).is_ok() {
            counters
                .bytes
                .fetch_add(packet.len() as u64, Ordering::Relaxed);
        }
    }
}

impl TunLink {
    /// Creates the namespace and the impaired link to it, and starts forwarding.
    pub fn create(impairment: PacketImpairment) -> Result<Self, String> {
        let (tag, subnet) = free_subnet("10.78")?;
        let namespace = format!("lgnetem-{tag:04x}");
        let host_if = format!("lgt{tag:04x}h");
        let inner_if = format!("lgt{tag:04x}n");
        let host_ip = format!("10.78.{subnet}.1");
        let inner_ip = format!("10.78.{subnet}.2");
        let host_tun = open_tun(&host_if)?;
        let inner_tun = open_tun(&inner_if)?;
        ip(&["netns", "add", &namespace])?;
        let link = Self {
            namespace,
            host_ip,
            inner_ip,
            stop: Arc::new(AtomicBool::new(false)),
            counters: Arc::new(Counters::default()),
            threads: Vec::new(),
        };
        // From here on, `link`'s drop removes the namespace if a step fails.
        let ns = link.namespace.as_str();
        ip(&["link", "set", &inner_if, "netns", ns])?;
        ip(&[
            "-n",
            ns,
            "addr",
            "add",
            &link.inner_ip,
            "peer",
            &link.host_ip,
            "dev",
            &inner_if,
        ])?;
        ip(&["-n", ns, "link", "set", &inner_if, "up"])?;
        ip(&["-n", ns, "link", "set", "lo", "up"])?;
        ip(&[
            "addr",
            "add",
            &link.host_ip,
            "peer",
            &link.inner_ip,
            "dev",
            &host_if,
        ])?;
        ip(&["link", "set", &host_if, "up"])?;
        link.start(host_tun, inner_tun, impairment)
    }

    fn start(
        mut self,
        host_tun: File,
        inner_tun: File,
        imp: PacketImpairment,
    ) -> Result<Self, String> {
        let host_tun = Arc::new(host_tun);
        let inner_tun = Arc::new(inner_tun);
        for (name, from, to, delay, stream) in [
            ("netem-up", &inner_tun, &host_tun, imp.up, 1_u64),
            ("netem-down", &host_tun, &inner_tun, imp.down, 2),
        ] {
            let (tx, rx) = sync_channel(QUEUE_PACKETS);
            let rng = SplitMix64(imp.seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15_u64));
            let (from, stop, counters) = (from.clone(), self.stop.clone(), self.counters.clone());
            let read = std::thread::Builder::new()
                .name(format!("{name}-read"))
                .spawn(move || reader(&from, delay, imp.loss, rng, &tx, &stop, &counters))
                .map_err(|e| format!("cannot start a thread: {e}"))?;
            self.threads.push(read);
            let (to, stop, counters) = (to.clone(), self.stop.clone(), self.counters.clone());
            let write = std::thread::Builder::new()
                .name(format!("{name}-write"))
                .spawn(move || writer(&to, &rx, &stop, &counters))
                .map_err(|e| format!("cannot start a thread: {e}"))?;
            self.threads.push(write);
        }
        Ok(self)
    }

    /// `program` run inside the namespace.
    pub fn command(&self, program: &Path, args: &[String]) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.namespace])
            .arg(program)
            .args(args);
        cmd
    }

    /// The counters so far.
    pub fn stats(&self) -> PacketStats {
        let c = &self.counters;
        PacketStats {
            packets: c.packets.load(Ordering::Relaxed),
            dropped: c.dropped.load(Ordering::Relaxed),
            overflow: c.overflow.load(Ordering::Relaxed),
            bytes: c.bytes.load(Ordering::Relaxed),
        }
    }
}

impl Drop for TunLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        // The TUN devices go with their descriptors (dropped with the threads); the namespace
        // is ours to remove.
        let _ = ip(&["netns", "del", &self.namespace]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// Bytes through the kernel's TCP over the impaired link arrive whole, in order, later
    /// than the delay, and the loss draws drop packets. Skipped without root.
    #[test]
    fn tcp_crosses_a_lossy_delayed_link_whole_and_late() {
        let imp = PacketImpairment {
            up: Duration::from_millis(100),
            down: Duration::from_millis(50),
            loss: 0.2,
            seed: 7,
        };
        let link = match TunLink::create(imp) {
            Ok(l) => l,
            Err(e) => {
                println!("SKIPPED: netem: {e}");
                return;
            }
        };
        let listener = TcpListener::bind(format!("{}:0", link.host_ip)).unwrap();
        let port = listener.local_addr().unwrap().port();
        let server = std::thread::Builder::new()
            .name("netem-test-server".into())
            .spawn(move || {
                let (mut s, _) = listener.accept().unwrap();
                let mut got = Vec::new();
                s.read_to_end(&mut got).unwrap();
                got
            })
            .unwrap();
        // A client inside the namespace: `bash`'s /dev/tcp sends 200 KB of a known pattern.
        let started = Instant::now();
        let script = format!(
            "head -c 200000 /dev/zero | tr '\\0' 'x' > /dev/tcp/{}/{port}",
            link.host_ip
        );
        let status = link
            .command(Path::new("bash"), &["-c".to_owned(), script])
            .status()
            .unwrap();
        assert!(status.success());
        let got = server.join().unwrap();
        let took = started.elapsed();
        assert_eq!(got.len(), 200_000);
        assert!(got.iter().all(|&b| b == b'x'));
        // The handshake alone crosses the link three times.
        assert!(took >= Duration::from_millis(200), "{took:?}");
        let stats = link.stats();
        assert!(stats.dropped > 0, "{stats:?}");
        assert!(stats.packets > 100, "{stats:?}");
    }
}
