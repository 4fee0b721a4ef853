//! Collectives for data-parallel training: a small [`Collective`] interface (rank, world, a
//! sum all-reduce and a broadcast from rank 0), [`Single`] for one process, and [`TcpRing`], a
//! ring all-reduce between processes over TCP. `Mpi` (feature `mpi`) runs the same ring over
//! MPI point-to-point messages.
//!
//! The ring (reduce-scatter, then all-gather; Patarasuk & Yuan 2009) splits the data into
//! `world` segments and moves one segment per round to the right neighbour, in pieces of at
//! most [`PIECE`] floats. Each segment is summed on exactly one path through the ring, always
//! the same one, and then copied: the result is bit-identical on every rank and from run to run,
//! which keeps the ranks' weights identical without ever comparing them. (`MPI_Allreduce`
//! promises neither: implementations may sum in a different order on different ranks.)
//!
//! Wire format (TCP): every message is a 24-byte header (magic, kind, sequence number, payload
//! length) and the payload; floats travel in the machines' byte order, which the rendezvous
//! checks is the same everywhere. A wrong header, a short message, a closed connection or no data
//! within the timeout is an [`Error::Collective`] naming the peer, and breaks the ring: every
//! later call fails at once instead of hanging.

use crate::{Error, Result};
use std::io::{Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// The ranks of a data-parallel run and the two operations training needs.
pub trait Collective {
    /// This process's rank, `0..world`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn world(&self) -> usize;
    /// `data` ← the element-wise sum of every rank's `data` (all ranks pass the same length).
    /// The result is bit-identical on every rank and deterministic run to run.
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()>;
    /// `data` ← rank 0's `data` (any length).
    fn broadcast(&mut self, data: &mut Vec<u8>) -> Result<()>;
}

/// One process: world 1, every operation a no-op.
#[derive(Clone, Copy, Debug, Default)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world(&self) -> usize {
        1
    }
    fn all_reduce_sum(&mut self, _data: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn broadcast(&mut self, _data: &mut Vec<u8>) -> Result<()> {
        Ok(())
    }
}

/// Largest message of the ring, in floats (1 MiB): it bounds the receive scratch and keeps MPI
/// counts far inside `i32`.
pub const PIECE: usize = 1 << 18;

/// What a message carries; a receiver that expects another kind is out of step with its peer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kind {
    Reduce = 1,
    Gather = 2,
    Broadcast = 3,
}

impl Kind {
    fn name(code: u8) -> &'static str {
        match code {
            1 => "all-reduce (reduce-scatter)",
            2 => "all-reduce (all-gather)",
            3 => "broadcast",
            _ => "unknown",
        }
    }
}

/// One ring round: send `send` to the right neighbour while receiving `recv` from the left.
pub(crate) trait Shift {
    fn shift(&mut self, kind: Kind, send: &[f32], recv: &mut [f32]) -> Result<()>;
}

/// Element range of segment `i` of `n` elements in `world` nearly equal segments.
fn segment(n: usize, world: usize, i: usize) -> std::ops::Range<usize> {
    i * n / world..(i + 1) * n / world
}

/// Disjoint `(&a, &mut b)` of one slice (`a` and `b` do not overlap).
fn split_pair(data: &mut [f32], a: std::ops::Range<usize>, b: std::ops::Range<usize>) -> (&[f32], &mut [f32]) {
    if a.start >= b.end {
        let (lo, hi) = data.split_at_mut(a.start);
        (&hi[..a.len()], &mut lo[b])
    } else {
        let (lo, hi) = data.split_at_mut(b.start);
        (&lo[a], &mut hi[..b.len()])
    }
}

/// The ring all-reduce of `data` over `t` (reduce-scatter, then all-gather). `scratch` holds
/// one received piece. Segment `c` is summed along ranks c, c+1, …, c−1 (mod world), the same
/// on every run, and then copied to every rank.
pub(crate) fn ring_all_reduce(
    t: &mut dyn Shift,
    rank: usize,
    world: usize,
    data: &mut [f32],
    scratch: &mut Vec<f32>,
) -> Result<()> {
    if world < 2 {
        return Ok(());
    }
    let n = data.len();
    let seg = |i: usize| segment(n, world, i % world);
    // Pieces: the send and receive segments of a round may differ in length by one element,
    // so the round runs over the longer one's pieces and an exhausted side sends or receives
    // an empty piece (the peer computes the same boundaries).
    let piece = |r: &std::ops::Range<usize>, p: usize| {
        let s = (r.start + p * PIECE).min(r.end);
        s..(s + PIECE).min(r.end)
    };
    let pieces = |a: &std::ops::Range<usize>, b: &std::ops::Range<usize>| a.len().max(b.len()).div_ceil(PIECE).max(1);
    scratch.resize(PIECE.min(n.div_ceil(world) + 1), 0.0);
    for k in 0..world - 1 {
        let (s, r) = (seg(rank + world - k), seg(rank + 2 * world - k - 1));
        for p in 0..pieces(&s, &r) {
            let (sp, rp) = (piece(&s, p), piece(&r, p));
            let recv = &mut scratch[..rp.len()];
            t.shift(Kind::Reduce, &data[sp], recv)?;
            for (d, x) in data[rp].iter_mut().zip(recv.iter()) {
                *d += *x;
            }
        }
    }
    for k in 0..world - 1 {
        let (s, r) = (seg(rank + 1 + world - k), seg(rank + world - k));
        for p in 0..pieces(&s, &r) {
            let (sp, rp) = (piece(&s, p), piece(&r, p));
            let (send, recv) = split_pair(data, sp, rp);
            t.shift(Kind::Gather, send, recv)?;
        }
    }
    Ok(())
}

/// Message header: magic, kind, sequence number (per direction, from 0), payload bytes.
const MAGIC: u32 = 0x444d_5252; // "DMRR"
const HEADER: usize = 24;
/// A header announcing more than this is garbage, not a message.
const MAX_PAYLOAD: u64 = 1 << 34;

fn header(kind: u8, seq: u64, len: u64) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[0..4].copy_from_slice(&MAGIC.to_le_bytes());
    h[4] = kind;
    h[8..16].copy_from_slice(&seq.to_le_bytes());
    h[16..24].copy_from_slice(&len.to_le_bytes());
    h
}

/// One direction of the ring: the connection and who is at its other end.
struct Link {
    stream: TcpStream,
    peer: usize,
    addr: SocketAddr,
    seq: u64,
}

impl Link {
    fn who(&self) -> String {
        format!("rank {} ({})", self.peer, self.addr)
    }

    /// Writes the header and `payload`.
    fn send(&mut self, rank: usize, kind: u8, payload: &[u8]) -> Result<()> {
        let h = header(kind, self.seq, payload.len() as u64);
        self.seq += 1;
        let who = self.who();
        let fail = |what: &str, e: std::io::Error| Error::Collective {
            rank,
            msg: format!("sending {} to {who}: {what}: {}", Kind::name(kind), describe(&e)),
        };
        self.stream.write_all(&h).map_err(|e| fail("header", e))?;
        self.stream.write_all(payload).map_err(|e| fail("payload", e))
    }

    /// Reads one message's header and checks it against (kind, the next sequence number, and
    /// `len` bytes, or any length up to `MAX_PAYLOAD` when `None`); returns the length.
    fn recv_header(&mut self, rank: usize, kind: u8, len: Option<usize>, timeout: Duration) -> Result<usize> {
        let mut h = [0u8; HEADER];
        self.read_exact(rank, &mut h, "a message header", timeout)?;
        let magic = u32::from_le_bytes(h[0..4].try_into().unwrap());
        let seq = u64::from_le_bytes(h[8..16].try_into().unwrap());
        let got = u64::from_le_bytes(h[16..24].try_into().unwrap());
        let bad = |msg: String| Err(Error::Collective { rank, msg: format!("from {}: {msg}", self.who()) });
        if magic != MAGIC {
            return bad(format!("not a dimer collective message (magic {magic:#010x})"));
        }
        if h[4] != kind {
            return bad(format!(
                "a `{}` message where `{}` was expected (the ranks are out of step: do they run the same \
                 command?)",
                Kind::name(h[4]),
                Kind::name(kind)
            ));
        }
        if seq != self.seq {
            return bad(format!("expected message {} in sequence, got {seq}", self.seq));
        }
        if let Some(l) = len {
            if got != l as u64 {
                return bad(format!(
                    "{} message of {got} bytes where {l} were expected (do all ranks reduce the same number \
                     of values?)",
                    Kind::name(kind)
                ));
            }
        } else if got > MAX_PAYLOAD {
            return bad(format!("{} message announces {got} bytes", Kind::name(kind)));
        }
        self.seq += 1;
        Ok(got as usize)
    }

    fn read_exact(&mut self, rank: usize, buf: &mut [u8], what: &str, timeout: Duration) -> Result<()> {
        let mut got = 0;
        while got < buf.len() {
            match self.stream.read(&mut buf[got..]) {
                Ok(0) => {
                    let msg = if got == 0 && what.contains("header") {
                        format!("{} closed the connection (did it exit or fail?)", self.who())
                    } else {
                        format!("{} closed the connection after {got} of {} bytes of {what}", self.who(), buf.len())
                    };
                    return Err(Error::Collective { rank, msg });
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    return Err(Error::Collective {
                        rank,
                        msg: format!(
                            "no data from {} for {:.0} s while reading {what} ({got} of {} bytes; is it alive? \
                             --collective-timeout raises the limit)",
                            self.who(),
                            timeout.as_secs_f64(),
                            buf.len()
                        ),
                    });
                }
                Err(e) => {
                    return Err(Error::Collective {
                        rank,
                        msg: format!("reading {what} from {}: {}", self.who(), describe(&e)),
                    })
                }
            }
        }
        Ok(())
    }
}

fn describe(e: &std::io::Error) -> String {
    match e.kind() {
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => "timed out".into(),
        std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset => {
            format!("{e} (the peer exited or failed)")
        }
        _ => e.to_string(),
    }
}

/// The byte view of floats (the wire carries native order; the rendezvous checks all ranks share it).
fn bytes(x: &[f32]) -> &[u8] {
    bytemuck::cast_slice(x)
}

fn bytes_mut(x: &mut [f32]) -> &mut [u8] {
    bytemuck::cast_slice_mut(x)
}

/// A ring of processes connected over TCP; see the module doc. Built by [`TcpRing::connect`]
/// (every rank) or, for rank 0 on an already bound listener, [`Rendezvous::ring`].
pub struct TcpRing {
    rank: usize,
    world: usize,
    timeout: Duration,
    /// To rank + 1 (send only) and from rank − 1 (receive only); `None` for world 1.
    links: Option<(Link, Link)>,
    /// Set by the first failure: the ring is then unusable.
    broken: Option<String>,
    scratch: Vec<f32>,
}

/// Start-up messages (length-prefixed JSON on the rendezvous and link connections).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
enum Hello {
    /// rank → rank 0: who I am and where my ring listener is.
    Join { version: u32, rank: usize, world: usize, little_endian: bool, port: u16 },
    /// rank 0 → rank: connect to your right neighbour here.
    Neighbour { addr: SocketAddr },
    /// rank 0 → rank: the run cannot form (the reason says why).
    Refused { reason: String },
    /// rank − 1 → rank, first on a ring link.
    Link { rank: usize },
}

const PROTOCOL: u32 = 1;

fn write_hello(s: &mut TcpStream, h: &Hello) -> std::io::Result<()> {
    let body = serde_json::to_vec(h).map_err(std::io::Error::other)?;
    s.write_all(&(body.len() as u32).to_le_bytes())?;
    s.write_all(&body)
}

fn read_hello(s: &mut TcpStream) -> std::io::Result<Hello> {
    let mut n = [0u8; 4];
    s.read_exact(&mut n)?;
    let n = u32::from_le_bytes(n) as usize;
    if n > 1 << 16 {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, format!("start-up message of {n} bytes")));
    }
    let mut body = vec![0u8; n];
    s.read_exact(&mut body)?;
    serde_json::from_slice(&body).map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
}

/// `addr` resolved to one socket address (the first).
fn resolve(rank: usize, addr: &str) -> Result<SocketAddr> {
    let bad = |msg: String| Error::Collective { rank, msg: format!("rendezvous `{addr}`: {msg}") };
    addr.to_socket_addrs()
        .map_err(|e| bad(format!("{e} (expected HOST:PORT)")))?
        .next()
        .ok_or_else(|| bad("resolves to no address".into()))
}

/// Connects to `addr`, retrying until `deadline` (the peer may not listen yet).
fn connect_retry(rank: usize, addr: SocketAddr, what: &str, deadline: Instant) -> Result<TcpStream> {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match TcpStream::connect_timeout(&addr, left.clamp(Duration::from_millis(1), Duration::from_secs(5))) {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() >= deadline => {
                return Err(Error::Collective {
                    rank,
                    msg: format!("cannot reach {what} at {addr}: {e} (is it running?)"),
                })
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// Accepts one connection on `l` before `deadline`.
fn accept_until(rank: usize, l: &TcpListener, what: &str, deadline: Instant) -> Result<(TcpStream, SocketAddr)> {
    let fail = |msg: String| Error::Collective { rank, msg };
    l.set_nonblocking(true).map_err(|e| fail(format!("listener: {e}")))?;
    loop {
        match l.accept() {
            Ok((s, a)) => {
                s.set_nonblocking(false).map_err(|e| fail(format!("{a}: {e}")))?;
                return Ok((s, a));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() >= deadline {
                    return Err(fail(format!("timed out waiting for {what}")));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(fail(format!("waiting for {what}: {e}"))),
        }
    }
}

fn setup_stream(rank: usize, s: &TcpStream, timeout: Duration) -> Result<()> {
    let fail = |e: std::io::Error| Error::Collective { rank, msg: format!("socket setup: {e}") };
    s.set_nodelay(true).map_err(fail)?;
    s.set_read_timeout(Some(timeout)).map_err(fail)?;
    s.set_write_timeout(Some(timeout)).map_err(fail)
}

/// Rank 0's listening socket, bound before the other ranks are told where it is (bind port 0
/// and read [`local_addr`](Rendezvous::local_addr) for a free port).
pub struct Rendezvous {
    listener: TcpListener,
}

impl Rendezvous {
    pub fn bind(addr: &str) -> Result<Rendezvous> {
        let a = resolve(0, addr)?;
        let listener = TcpListener::bind(a).map_err(|e| Error::Collective {
            rank: 0,
            msg: format!(
                "cannot listen on rendezvous {a}: {e}{}",
                if e.kind() == std::io::ErrorKind::AddrNotAvailable {
                    " (not an address of this machine: rank 0 must run on the rendezvous host)"
                } else {
                    ""
                }
            ),
        })?;
        Ok(Rendezvous { listener })
    }

    pub fn local_addr(&self) -> Result<SocketAddr> {
        self.listener.local_addr().map_err(|e| Error::Collective { rank: 0, msg: format!("rendezvous: {e}") })
    }

    /// Rank 0 of `world`: waits (up to `timeout`) for ranks 1..world to join, tells each its
    /// right neighbour, and links the ring. Any bad joiner (a rank twice, out of range, another
    /// world size, another protocol or byte order) refuses the whole run, with the reason sent to
    /// every rank that joined.
    pub fn ring(self, world: usize, timeout: Duration) -> Result<TcpRing> {
        if world == 0 {
            return Err(Error::Collective { rank: 0, msg: "world size 0".into() });
        }
        if world == 1 {
            return Ok(TcpRing { rank: 0, world, timeout, links: None, broken: None, scratch: Vec::new() });
        }
        let deadline = Instant::now() + timeout;
        let fail = |msg: String| Error::Collective { rank: 0, msg };
        let mut joined: Vec<Option<(TcpStream, SocketAddr)>> = (0..world).map(|_| None).collect();
        let mut problem: Option<String> = None;
        let mut waiting = world - 1;
        while waiting > 0 && problem.is_none() {
            let missing: Vec<String> = (1..world).filter(|r| joined[*r].is_none()).map(|r| r.to_string()).collect();
            let what = format!("rank(s) {} to join the rendezvous", missing.join(", "));
            let (mut s, peer) = accept_until(0, &self.listener, &what, deadline)?;
            setup_stream(0, &s, timeout)?;
            let hello = read_hello(&mut s).map_err(|e| fail(format!("{peer} sent no valid join message: {e}")))?;
            match hello {
                Hello::Join { version, rank, world: w, little_endian, port } => {
                    if version != PROTOCOL {
                        problem = Some(format!("rank {rank} at {peer} speaks protocol {version}, rank 0 {PROTOCOL}"));
                    } else if w != world {
                        problem =
                            Some(format!("rank {rank} at {peer} was started with world {w}, rank 0 with {world}"));
                    } else if rank == 0 || rank >= world {
                        problem = Some(format!("{peer} claims rank {rank}, outside 1..{world}"));
                    } else if joined[rank].is_some() {
                        problem = Some(format!("rank {rank} joined twice (again from {peer})"));
                    } else if little_endian != cfg!(target_endian = "little") {
                        problem = Some(format!("rank {rank} at {peer} has another byte order than rank 0"));
                    } else {
                        joined[rank] = Some((s, SocketAddr::new(peer.ip(), port)));
                        waiting -= 1;
                        continue;
                    }
                    let _ = write_hello(&mut s, &Hello::Refused { reason: problem.clone().unwrap() });
                }
                other => problem = Some(format!("{peer} sent {other:?} instead of joining")),
            }
        }
        if let Some(reason) = problem {
            for (s, _) in joined.iter_mut().flatten() {
                let _ = write_hello(s, &Hello::Refused { reason: reason.clone() });
            }
            return Err(fail(format!("rendezvous refused: {reason}")));
        }
        // Rank world−1's right neighbour is rank 0: it links to this listener.
        let mine = self.local_addr()?;
        for r in 1..world {
            let right = if r + 1 < world { joined[r + 1].as_ref().unwrap().1 } else { mine };
            let (s, a) = joined[r].as_mut().unwrap();
            let right = if r + 1 == world && right.ip().is_unspecified() {
                // Bound to 0.0.0.0: the address this rank reached us at.
                SocketAddr::new(s.local_addr().map(|l| l.ip()).unwrap_or(right.ip()), right.port())
            } else {
                right
            };
            write_hello(s, &Hello::Neighbour { addr: right })
                .map_err(|e| fail(format!("telling rank {r} ({a}) its neighbour: {e}")))?;
        }
        let right_addr = joined[1].as_ref().unwrap().1;
        let mut right = connect_retry(0, right_addr, "rank 1", deadline)?;
        setup_stream(0, &right, timeout)?;
        write_hello(&mut right, &Hello::Link { rank: 0 }).map_err(|e| fail(format!("linking to rank 1: {e}")))?;
        let (mut left, left_addr) = accept_until(0, &self.listener, &format!("rank {} to link", world - 1), deadline)?;
        setup_stream(0, &left, timeout)?;
        match read_hello(&mut left) {
            Ok(Hello::Link { rank }) if rank == world - 1 => {}
            other => return Err(fail(format!("expected rank {}'s link from {left_addr}, got {other:?}", world - 1))),
        }
        Ok(TcpRing {
            rank: 0,
            world,
            timeout,
            links: Some((
                Link { stream: right, peer: 1, addr: right_addr, seq: 0 },
                Link { stream: left, peer: world - 1, addr: left_addr, seq: 0 },
            )),
            broken: None,
            scratch: Vec::new(),
        })
    }
}

impl TcpRing {
    /// Joins the ring of `world` processes whose rank 0 listens on `rendezvous` (HOST:PORT):
    /// rank 0 binds it, the others connect (retrying until rank 0 is up). Every wait, at start-up
    /// and in each later operation, gives up after `timeout` with an error naming the peer.
    pub fn connect(rank: usize, world: usize, rendezvous: &str, timeout: Duration) -> Result<TcpRing> {
        if rank >= world {
            return Err(Error::Collective { rank, msg: format!("rank {rank} is outside world {world}") });
        }
        if rank == 0 {
            return Rendezvous::bind(rendezvous)?.ring(world, timeout);
        }
        let fail = |msg: String| Error::Collective { rank, msg };
        let deadline = Instant::now() + timeout;
        let root = resolve(rank, rendezvous)?;
        let mut s = connect_retry(rank, root, "rank 0's rendezvous", deadline)?;
        setup_stream(rank, &s, timeout)?;
        // Listen where rank 0 reached us from, so that the address it hands on is routable.
        let ip: IpAddr = s.local_addr().map_err(|e| fail(format!("rendezvous socket: {e}")))?.ip();
        let listener =
            TcpListener::bind(SocketAddr::new(ip, 0)).map_err(|e| fail(format!("ring listener on {ip}: {e}")))?;
        let port = listener.local_addr().map_err(|e| fail(format!("ring listener: {e}")))?.port();
        let join = Hello::Join { version: PROTOCOL, rank, world, little_endian: cfg!(target_endian = "little"), port };
        write_hello(&mut s, &join).map_err(|e| fail(format!("joining rank 0 at {root}: {e}")))?;
        let right_addr = match read_hello(&mut s) {
            Ok(Hello::Neighbour { addr }) => addr,
            Ok(Hello::Refused { reason }) => return Err(fail(format!("rank 0 refused the run: {reason}"))),
            Ok(other) => return Err(fail(format!("rank 0 at {root} sent {other:?}"))),
            Err(e) => return Err(fail(format!("waiting for rank 0 at {root} to start the ring: {}", describe(&e)))),
        };
        let right_peer = (rank + 1) % world;
        let mut right = connect_retry(rank, right_addr, &format!("rank {right_peer}"), deadline)?;
        setup_stream(rank, &right, timeout)?;
        write_hello(&mut right, &Hello::Link { rank })
            .map_err(|e| fail(format!("linking to rank {right_peer} at {right_addr}: {e}")))?;
        let (mut left, left_addr) = accept_until(rank, &listener, &format!("rank {} to link", rank - 1), deadline)?;
        setup_stream(rank, &left, timeout)?;
        match read_hello(&mut left) {
            Ok(Hello::Link { rank: r }) if r == rank - 1 => {}
            other => return Err(fail(format!("expected rank {}'s link from {left_addr}, got {other:?}", rank - 1))),
        }
        Ok(TcpRing {
            rank,
            world,
            timeout,
            links: Some((
                Link { stream: right, peer: right_peer, addr: right_addr, seq: 0 },
                Link { stream: left, peer: rank - 1, addr: left_addr, seq: 0 },
            )),
            broken: None,
            scratch: Vec::new(),
        })
    }

    fn check(&self) -> Result<()> {
        match &self.broken {
            Some(why) => Err(Error::Collective { rank: self.rank, msg: format!("the ring broke earlier: {why}") }),
            None => Ok(()),
        }
    }

    /// Records the first failure (the ring is unusable after it) and shuts the sockets, so the
    /// neighbours fail at once too instead of waiting for their timeout.
    fn poison<T>(&mut self, r: Result<T>) -> Result<T> {
        if let Err(e) = &r {
            self.broken.get_or_insert_with(|| e.to_string());
            if let Some((right, left)) = &self.links {
                let _ = right.stream.shutdown(std::net::Shutdown::Both);
                let _ = left.stream.shutdown(std::net::Shutdown::Both);
            }
        }
        r
    }
}

/// The TCP side of one ring round: the send runs on a scoped thread while this one receives
/// (both block on full socket buffers otherwise).
struct TcpShift<'a> {
    rank: usize,
    timeout: Duration,
    right: &'a mut Link,
    left: &'a mut Link,
}

impl Shift for TcpShift<'_> {
    fn shift(&mut self, kind: Kind, send: &[f32], recv: &mut [f32]) -> Result<()> {
        let (rank, timeout) = (self.rank, self.timeout);
        let right = &mut *self.right;
        let left = &mut *self.left;
        std::thread::scope(|sc| {
            let writer = sc.spawn(move || right.send(rank, kind as u8, bytes(send)));
            let got = left
                .recv_header(rank, kind as u8, Some(recv.len() * 4), timeout)
                .and_then(|_| left.read_exact(rank, bytes_mut(recv), Kind::name(kind as u8), timeout));
            if got.is_err() {
                // Unblock a writer stuck on a peer that no longer reads.
                let _ = left.stream.shutdown(std::net::Shutdown::Both);
            }
            let sent =
                writer.join().unwrap_or_else(|_| Err(Error::Collective { rank, msg: "sender thread panicked".into() }));
            got.and(sent)
        })
    }
}

impl Collective for TcpRing {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.world
    }

    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()> {
        self.check()?;
        let Some((right, left)) = self.links.as_mut() else { return Ok(()) };
        let mut t = TcpShift { rank: self.rank, timeout: self.timeout, right, left };
        let r = ring_all_reduce(&mut t, self.rank, self.world, data, &mut self.scratch);
        self.poison(r)
    }

    fn broadcast(&mut self, data: &mut Vec<u8>) -> Result<()> {
        self.check()?;
        let (rank, world, timeout) = (self.rank, self.world, self.timeout);
        let Some((right, left)) = self.links.as_mut() else { return Ok(()) };
        let code = Kind::Broadcast as u8;
        // Down the ring: 0 → 1 → … → world−1.
        let r = (|| {
            if rank > 0 {
                let n = left.recv_header(rank, code, None, timeout)?;
                data.resize(n, 0);
                left.read_exact(rank, data, "a broadcast", timeout)?;
            }
            if rank + 1 < world {
                right.send(rank, code, data)?;
            }
            Ok(())
        })();
        self.poison(r)
    }
}

impl Drop for TcpRing {
    fn drop(&mut self) {
        if let Some((right, _)) = &self.links {
            let _ = right.stream.shutdown(std::net::Shutdown::Write);
        }
    }
}
