//! Byte transports for MAVLink links — TCP server, TCP client, UDP, serial — behind one
//! [`MavConn`] that frames, counts and reconnects.
//!
//! rust-mavlink's `tcpin:` serves one client, never reconnects and leaves Nagle on (23 lockstep
//! steps/s measured here), so sockets are owned here: non-blocking, `TCP_NODELAY`, waited on
//! with `poll(2)`. A TCP server replaces a lost client with the next one; a TCP client and a
//! serial port reopen after a loss; UDP reads one sender — the configured peer, or else the
//! first heard, until it falls silent for [`PIN_RELEASE`] — and drops and counts the others
//! (`senders = "any"`: every sender, replies to the peer or the last).

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::os::fd::{AsRawFd, RawFd};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;

use crate::config::{Senders, Transport};
use crate::error::{BridgeError, Result, io};
use crate::link::{Encoder, FrameParser, LinkStats, Received};
use crate::signing::{Rejection, SecretKey, timestamp_from_unix_us};

/// termios speed constant of a baud rate, if POSIX/Linux has one.
pub fn baud_constant(baud: u32) -> Option<libc::speed_t> {
    Some(match baud {
        9600 => libc::B9600,
        19200 => libc::B19200,
        38400 => libc::B38400,
        57600 => libc::B57600,
        115_200 => libc::B115200,
        230_400 => libc::B230400,
        460_800 => libc::B460800,
        500_000 => libc::B500000,
        921_600 => libc::B921600,
        1_000_000 => libc::B1000000,
        1_500_000 => libc::B1500000,
        2_000_000 => libc::B2000000,
        3_000_000 => libc::B3000000,
        _ => return None,
    })
}

/// Waits until `fd` is readable (or writable) or `timeout` passes. True if ready.
fn poll_fd(fd: RawFd, write: bool, timeout: Duration) -> bool {
    let mut p = libc::pollfd {
        fd,
        events: if write { libc::POLLOUT } else { libc::POLLIN },
        revents: 0,
    };
    let ms = if timeout.is_zero() {
        0
    } else {
        timeout.as_millis().clamp(1, i32::MAX as u128) as libc::c_int
    };
    // SAFETY: `p` is one valid pollfd for the duration of the call.
    let rc = unsafe { libc::poll(&mut p, 1, ms) };
    rc > 0
}

fn resolve(addr: &str) -> Result<SocketAddr> {
    addr.to_socket_addrs()
        .map_err(io(format!("resolving {addr}")))?
        .next()
        .ok_or_else(|| BridgeError::Io {
            what: format!("resolving {addr}"),
            source: std::io::Error::new(ErrorKind::NotFound, "no address"),
        })
}

/// A serial device in raw 8N1 mode.
#[derive(Debug)]
struct Serial {
    file: std::fs::File,
}

impl Serial {
    fn open(device: &str, baud: u32) -> std::io::Result<Self> {
        use std::os::unix::fs::OpenOptionsExt;
        let speed = baud_constant(baud)
            .ok_or_else(|| std::io::Error::new(ErrorKind::InvalidInput, "unsupported baud"))?;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
            .open(device)?;
        let fd = file.as_raw_fd();
        // SAFETY: `t` is a valid termios written by tcgetattr before use; `fd` is open.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(fd, &mut t) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::cfmakeraw(&mut t);
            t.c_cflag |= libc::CLOCAL | libc::CREAD;
            t.c_cflag &= !(libc::CRTSCTS | libc::CSTOPB | libc::PARENB);
            t.c_cc[libc::VMIN] = 0;
            t.c_cc[libc::VTIME] = 0;
            if libc::cfsetispeed(&mut t, speed) != 0
                || libc::cfsetospeed(&mut t, speed) != 0
                || libc::tcsetattr(fd, libc::TCSANOW, &t) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(Self { file })
    }
}

#[derive(Debug)]
enum Conn {
    TcpServer {
        listener: TcpListener,
        client: Option<TcpStream>,
    },
    TcpClient {
        address: String,
        stream: Option<TcpStream>,
        next_try: Instant,
    },
    Udp {
        socket: UdpSocket,
        peer: Option<SocketAddr>,
        fixed_peer: bool,
        senders: Senders,
        /// When the accepted sender was last heard (a learned pin is released after
        /// [`PIN_RELEASE`] of silence).
        last_heard: Option<Instant>,
    },
    Serial {
        device: String,
        baud: u32,
        port: Option<Serial>,
        next_try: Instant,
    },
}

const RETRY: Duration = Duration::from_millis(500);

/// How long a learned, pinned UDP sender may stay silent before another may take its place
/// (a client that restarts on a new port gets back in; PX4 and MAVSDK send at ≥ 1 Hz).
pub const PIN_RELEASE: Duration = Duration::from_secs(3);

/// One MAVLink link: transport + parser + encoder + statistics.
#[derive(Debug)]
pub struct MavConn {
    conn: Conn,
    parser: FrameParser,
    queue: VecDeque<Received>,
    encoder: Encoder,
    /// Counters of this link.
    pub stats: LinkStats,
    name: String,
    /// MAVLink 2 signing on: the parser and encoder read the wall clock we give them.
    signing: bool,
    /// Kinds of refused frame already logged (one line per kind; the counters have the rest).
    logged: Vec<Rejection>,
}

/// The MAVLink signing clock now: 10 µs units since 2015 (`crate::signing`), from the wall
/// clock, as the signing spec asks.
fn signing_clock() -> u64 {
    let unix_us = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX));
    timestamp_from_unix_us(unix_us)
}

/// Logs the first refused frame of each kind on link `name`, naming its source.
fn log_refused(
    parser: &mut FrameParser,
    logged: &mut Vec<Rejection>,
    name: &str,
    source: impl FnOnce() -> String,
) {
    if let Some(r) = parser.take_refused()
        && !logged.contains(&r.why)
    {
        logged.push(r.why);
        eprintln!(
            "bridge: {name}: frame from {} (system {}, component {}) dropped: {}; later ones are counted in link-stats.json",
            source(),
            r.system_id,
            r.component_id,
            r.why.describe()
        );
    }
}

impl MavConn {
    /// Opens `transport` (binds servers and UDP sockets now; clients connect lazily), sending
    /// as `system_id`/`component_id`. `name` appears in logs and errors.
    pub fn open(
        name: &str,
        transport: &Transport,
        system_id: u8,
        component_id: u8,
    ) -> Result<Self> {
        let conn = match transport {
            Transport::TcpServer { bind } => {
                let listener = TcpListener::bind(resolve(bind)?)
                    .map_err(io(format!("{name}: binding {bind}")))?;
                listener
                    .set_nonblocking(true)
                    .map_err(io(format!("{name}: non-blocking listener")))?;
                Conn::TcpServer {
                    listener,
                    client: None,
                }
            }
            Transport::TcpClient { address } => Conn::TcpClient {
                address: address.clone(),
                stream: None,
                next_try: Instant::now(),
            },
            Transport::Udp {
                bind,
                peer,
                senders,
            } => {
                let socket = UdpSocket::bind(resolve(bind)?)
                    .map_err(io(format!("{name}: binding {bind}")))?;
                socket
                    .set_nonblocking(true)
                    .map_err(io(format!("{name}: non-blocking socket")))?;
                let peer = match peer {
                    Some(p) => Some(resolve(p)?),
                    None => None,
                };
                Conn::Udp {
                    socket,
                    fixed_peer: peer.is_some(),
                    peer,
                    senders: *senders,
                    last_heard: None,
                }
            }
            Transport::Serial { device, baud } => Conn::Serial {
                device: device.clone(),
                baud: *baud,
                port: None,
                next_try: Instant::now(),
            },
        };
        Ok(Self {
            conn,
            parser: FrameParser::new(),
            queue: VecDeque::new(),
            encoder: Encoder::new(system_id, component_id),
            stats: LinkStats::default(),
            name: name.to_owned(),
            signing: false,
            logged: Vec::new(),
        })
    }

    /// The same link with MAVLink 2 signing when `signing` is `Some((key, link id))`: every
    /// frame sent is signed, and only frames signed with the key, newer than their stream's
    /// last, are read (the rest dropped and counted). A UDP sender is accepted (and pinned) by
    /// its first frame that is read, so unsigned or forged traffic never takes the link.
    pub fn with_signing(mut self, signing: Option<(SecretKey, u8)>) -> Self {
        if let Some((key, link_id)) = signing {
            self.parser = FrameParser::signed(key.clone());
            self.encoder = Encoder::signed(
                self.encoder.system_id,
                self.encoder.component_id,
                key,
                link_id,
            );
            self.signing = true;
        }
        self
    }

    /// The local address of a TCP server or UDP socket (useful with port 0).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.conn {
            Conn::TcpServer { listener, .. } => listener.local_addr().ok(),
            Conn::Udp { socket, .. } => socket.local_addr().ok(),
            _ => None,
        }
    }

    /// True while a peer is connected (UDP: once one is known).
    pub fn connected(&self) -> bool {
        match &self.conn {
            Conn::TcpServer { client, .. } => client.is_some(),
            Conn::TcpClient { stream, .. } => stream.is_some(),
            Conn::Udp { peer, .. } => peer.is_some(),
            Conn::Serial { port, .. } => port.is_some(),
        }
    }

    /// The link's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    fn lost(&mut self, why: &str) {
        self.parser.end_of_input(&mut self.stats);
        let dropped = match &mut self.conn {
            Conn::TcpServer { client, .. } => client.take().is_some(),
            Conn::TcpClient {
                stream, next_try, ..
            } => {
                *next_try = Instant::now() + RETRY;
                stream.take().is_some()
            }
            Conn::Serial { port, next_try, .. } => {
                *next_try = Instant::now() + RETRY;
                port.take().is_some()
            }
            Conn::Udp { .. } => false,
        };
        if dropped {
            self.stats.disconnects += 1;
            eprintln!(
                "bridge: {}: peer lost ({why}); waiting for it to come back",
                self.name
            );
        }
    }

    /// Accepts / connects / reopens as the transport needs. Non-blocking.
    fn maintain(&mut self) {
        let now = Instant::now();
        let mut connected = false;
        match &mut self.conn {
            Conn::TcpServer { listener, client } => {
                if let Ok((s, addr)) = listener.accept()
                    && s.set_nodelay(true).is_ok()
                    && s.set_nonblocking(true).is_ok()
                {
                    if client.replace(s).is_some() {
                        self.stats.disconnects += 1;
                    }
                    self.parser.reset();
                    eprintln!("bridge: {}: client {addr} connected", self.name);
                    connected = true;
                }
            }
            Conn::TcpClient {
                address,
                stream,
                next_try,
            } if stream.is_none() && now >= *next_try => {
                *next_try = now + RETRY;
                if let Ok(addr) = resolve(address)
                    && let Ok(s) = TcpStream::connect_timeout(&addr, Duration::from_millis(200))
                    && s.set_nodelay(true).is_ok()
                    && s.set_nonblocking(true).is_ok()
                {
                    *stream = Some(s);
                    connected = true;
                }
            }
            Conn::Serial {
                device,
                baud,
                port,
                next_try,
            } if port.is_none() && now >= *next_try => {
                *next_try = now + RETRY;
                if let Ok(p) = Serial::open(device, *baud) {
                    *port = Some(p);
                    connected = true;
                }
            }
            _ => {}
        }
        if connected {
            self.stats.connects += 1;
            self.parser.reset();
        }
    }

    fn fd(&self) -> Option<RawFd> {
        match &self.conn {
            Conn::TcpServer { client, .. } => client.as_ref().map(|s| s.as_raw_fd()),
            Conn::TcpClient { stream, .. } => stream.as_ref().map(|s| s.as_raw_fd()),
            Conn::Udp { socket, .. } => Some(socket.as_raw_fd()),
            Conn::Serial { port, .. } => port.as_ref().map(|p| p.file.as_raw_fd()),
        }
    }

    fn listen_fd(&self) -> Option<RawFd> {
        match &self.conn {
            Conn::TcpServer { listener, .. } => Some(listener.as_raw_fd()),
            _ => None,
        }
    }

    /// Reads whatever is available now into the queue. Returns false if nothing was read.
    fn read_available(&mut self) -> bool {
        let mut buf = [0u8; 4096];
        let mut any = false;
        loop {
            let r = match &mut self.conn {
                Conn::TcpServer {
                    client: Some(s), ..
                }
                | Conn::TcpClient {
                    stream: Some(s), ..
                } => s.read(&mut buf),
                Conn::Serial { port: Some(p), .. } => p.file.read(&mut buf),
                Conn::Udp {
                    socket,
                    peer,
                    fixed_peer,
                    senders,
                    last_heard,
                } => match socket.recv_from(&mut buf) {
                    Ok((n, from)) => {
                        let now = Instant::now();
                        let pinned = *senders == Senders::Pinned;
                        let released = !*fixed_peer
                            && last_heard.is_none_or(|t| now.duration_since(t) > PIN_RELEASE);
                        if pinned && peer.is_some_and(|p| p != from) && !released {
                            // another sender while one is accepted: dropped, counted, the
                            // first of them named in the log
                            if self.stats.foreign_datagrams == 0 {
                                eprintln!(
                                    "bridge: {}: datagrams from {from} dropped (the link is pinned to {})",
                                    self.name,
                                    peer.map_or_else(String::new, |p| p.to_string())
                                );
                            }
                            self.stats.foreign_datagrams += 1;
                            continue;
                        }
                        if self.signing {
                            self.parser.set_clock(signing_clock());
                        }
                        let before = self.queue.len();
                        self.parser.push(&buf[..n], &mut self.stats);
                        while let Some(m) = self.parser.next(&mut self.stats) {
                            self.queue.push_back(m);
                        }
                        self.parser.end_of_input(&mut self.stats);
                        log_refused(&mut self.parser, &mut self.logged, &self.name, || {
                            from.to_string()
                        });
                        // a sender is accepted (and, pinned, holds the link) by its first
                        // frame that is read: garbage or refused frames never take the link
                        if self.queue.len() > before {
                            if !*fixed_peer && *peer != Some(from) {
                                *peer = Some(from);
                                self.stats.connects += 1;
                            }
                            *last_heard = Some(now);
                        }
                        any = true;
                        continue;
                    }
                    Err(e)
                        if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) =>
                    {
                        return any;
                    }
                    // ICMP port unreachable from a peer that is not up yet: not a loss.
                    Err(e) if e.kind() == ErrorKind::ConnectionRefused => return any,
                    Err(_) => return any,
                },
                _ => return any,
            };
            match r {
                Ok(0) => {
                    // Serial ports read 0 when idle; streams mean EOF.
                    if matches!(self.conn, Conn::Serial { .. }) {
                        return any;
                    }
                    self.lost("closed by peer");
                    return any;
                }
                Ok(n) => {
                    if self.signing {
                        self.parser.set_clock(signing_clock());
                    }
                    self.parser.push(&buf[..n], &mut self.stats);
                    while let Some(m) = self.parser.next(&mut self.stats) {
                        self.queue.push_back(m);
                    }
                    let conn = &self.conn;
                    log_refused(
                        &mut self.parser,
                        &mut self.logged,
                        &self.name,
                        || match conn {
                            Conn::TcpServer {
                                client: Some(s), ..
                            }
                            | Conn::TcpClient {
                                stream: Some(s), ..
                            } => s
                                .peer_addr()
                                .map_or_else(|_| "tcp".into(), |a| a.to_string()),
                            Conn::Serial { device, .. } => device.clone(),
                            _ => String::new(),
                        },
                    );
                    any = true;
                }
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) => {
                    return any;
                }
                Err(e) => {
                    self.lost(&e.to_string());
                    return any;
                }
            }
        }
    }

    /// The next message, waiting up to `timeout` (zero: only what is there now). Bad input is
    /// counted and skipped; a lost peer is counted and awaited again. `None` on timeout.
    pub fn recv(&mut self, timeout: Duration) -> Option<Received> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(m) = self.queue.pop_front() {
                return Some(m);
            }
            self.maintain();
            if self.read_available() {
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            let left = deadline - now;
            match (self.fd(), self.listen_fd()) {
                (Some(fd), _) => {
                    // Keep an eye on new TCP clients while one is connected.
                    let slice = if self.listen_fd().is_some() {
                        left.min(Duration::from_millis(50))
                    } else {
                        left
                    };
                    poll_fd(fd, false, slice);
                }
                (None, Some(lfd)) => {
                    poll_fd(lfd, false, left.min(Duration::from_millis(50)));
                }
                (None, None) => std::thread::sleep(left.min(Duration::from_millis(10))),
            }
        }
    }

    /// Waits up to `timeout` for a peer. True once connected.
    pub fn wait_connected(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            self.maintain();
            if self.connected() {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            match self.listen_fd() {
                Some(fd) => {
                    poll_fd(fd, false, Duration::from_millis(20));
                }
                None => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    /// Sends one message. False if there is no peer or the send failed (counted; the link is
    /// then re-established by the next `recv`/`send`).
    pub fn send(&mut self, msg: &MavMessage) -> bool {
        if self.signing {
            self.encoder.set_clock(signing_clock());
        }
        let bytes = self.encoder.encode(msg);
        self.send_raw(&bytes)
    }

    /// Sends raw bytes (tests use this to inject bad frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> bool {
        self.maintain();
        let res = match &mut self.conn {
            Conn::TcpServer {
                client: Some(s), ..
            }
            | Conn::TcpClient {
                stream: Some(s), ..
            } => write_all_nb(s, bytes),
            Conn::Serial { port: Some(p), .. } => write_all_nb(&mut p.file, bytes),
            Conn::Udp {
                socket,
                peer: Some(p),
                ..
            } => socket.send_to(bytes, *p).map(|_| ()),
            _ => return false,
        };
        match res {
            Ok(()) => {
                self.stats.frames_tx += 1;
                self.stats.bytes_tx += bytes.len() as u64;
                true
            }
            Err(e) => {
                self.stats.send_errors += 1;
                if !matches!(self.conn, Conn::Udp { .. }) {
                    self.lost(&e.to_string());
                }
                false
            }
        }
    }
}

/// `write_all` on a non-blocking fd: waits (≤ 1 s per stall) for room.
fn write_all_nb<W: Write + AsRawFd>(w: &mut W, mut bytes: &[u8]) -> std::io::Result<()> {
    while !bytes.is_empty() {
        match w.write(bytes) {
            Ok(0) => return Err(ErrorKind::WriteZero.into()),
            Ok(n) => bytes = &bytes[n..],
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                if !poll_fd(w.as_raw_fd(), true, Duration::from_secs(1)) {
                    return Err(ErrorKind::TimedOut.into());
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType};

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    /// A UDP link on loopback with `senders`, and two clients that each send one heartbeat.
    fn two_senders(senders: Senders) -> (MavConn, usize) {
        let transport = Transport::Udp {
            bind: "127.0.0.1:0".into(),
            peer: None,
            senders,
        };
        let mut link = MavConn::open("test", &transport, 1, 1).unwrap();
        let to = link.local_addr().unwrap();
        let mut enc = Encoder::new(255, 190);
        let first = UdpSocket::bind("127.0.0.1:0").unwrap();
        let second = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut got = 0;
        for sock in [&first, &second, &first, &second] {
            sock.send_to(&enc.encode(&heartbeat()), to).unwrap();
            if link.recv(Duration::from_millis(200)).is_some() {
                got += 1;
            }
        }
        (link, got)
    }

    #[test]
    fn a_pinned_udp_link_reads_only_its_first_sender_and_counts_the_rest() {
        // GIVEN a link with no configured peer, pinned (the default)
        // WHEN two clients send in turn
        let (link, got) = two_senders(Senders::default());
        // THEN only the first client's two frames are read; the other's are dropped and counted
        assert_eq!(got, 2);
        assert_eq!(link.stats.foreign_datagrams, 2);
        assert_eq!(link.stats.connects, 1);
    }

    #[test]
    fn garbage_or_an_unsigned_frame_never_takes_a_pinned_signed_link() {
        // GIVEN a pinned UDP link with a key and no configured peer
        let key = SecretKey::new([3; 32]);
        let transport = Transport::Udp {
            bind: "127.0.0.1:0".into(),
            peer: None,
            senders: Senders::Pinned,
        };
        let mut link = MavConn::open("test", &transport, 1, 1)
            .unwrap()
            .with_signing(Some((key.clone(), 1)));
        let to = link.local_addr().unwrap();
        let (noise, client) = (
            UdpSocket::bind("127.0.0.1:0").unwrap(),
            UdpSocket::bind("127.0.0.1:0").unwrap(),
        );
        // WHEN one sender sends garbage and an unsigned frame first, then another a signed one
        noise.send_to(b"\xfd\x01garbage", to).unwrap();
        noise
            .send_to(&Encoder::new(255, 190).encode(&heartbeat()), to)
            .unwrap();
        assert!(link.recv(Duration::from_millis(200)).is_none());
        let mut signed = Encoder::signed(255, 190, key, 0);
        signed.set_clock(signing_clock());
        client.send_to(&signed.encode(&heartbeat()), to).unwrap();
        // THEN the signed sender is read and holds the link; the other one is now foreign
        assert!(link.recv(Duration::from_millis(500)).is_some());
        noise
            .send_to(&Encoder::new(255, 190).encode(&heartbeat()), to)
            .unwrap();
        assert!(link.recv(Duration::from_millis(200)).is_none());
        assert_eq!(link.stats.connects, 1);
        assert_eq!(link.stats.unsigned_dropped, 1);
        assert_eq!(link.stats.foreign_datagrams, 1);
        // and what it sends is signed
        link.send(&heartbeat());
        let mut buf = [0u8; 512];
        let n = client.recv(&mut buf).unwrap();
        assert_eq!(buf[2] & 1, 1, "signed flag");
        assert_eq!(buf[n - 13], 1, "our link id");
    }

    #[test]
    fn a_link_open_to_any_sender_reads_both() {
        let (link, got) = two_senders(Senders::Any);
        assert_eq!(got, 4);
        assert_eq!(link.stats.foreign_datagrams, 0);
    }
}
