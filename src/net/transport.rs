//! The one module that owns sockets: TCP listeners and connections, length-prefixed messages,
//! fixed-size frames, and the kernel's TCP_INFO. Every read here is cancel-safe (bytes go into a
//! buffer the reader keeps), so callers can race reads against other events in `select!`.
//!
//! Memory follows what a peer actually sent, never what it announced: a length prefix is
//! checked against the cap of what the reader expects ([`Reader::expect`], [`proto::caps`])
//! before any of the body is buffered, and the buffer grows by at most [`READ_CHUNK`] per read.

use std::io;
use std::net::SocketAddr;
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::time::Duration;

use serde::{de::DeserializeOwned, Serialize};
use thiserror::Error;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::proto::{self, ProtoError};
use super::retry::{Backoff, Policy};

#[derive(Debug, Error)]
pub enum TransportError {
    #[error("i/o: {0}")]
    Io(#[from] io::Error),
    #[error("protocol: {0}")]
    Proto(#[from] ProtoError),
    #[error("connection closed by peer")]
    Closed,
    #[error("timed out after {0:?}")]
    Timeout(Duration),
}

pub struct Listener(TcpListener);

/// Connections a listening port holds at once before they authenticate; more are refused at
/// once (`Busy`) until one authenticates, fails or passes its deadline.
pub const UNAUTHENTICATED_SLOTS: usize = 64;

/// The slots of one listening port for connections that have not authenticated yet.
#[derive(Clone)]
pub struct Gate(Arc<Semaphore>);

impl Gate {
    pub fn new(slots: usize) -> Self {
        Self(Arc::new(Semaphore::new(slots)))
    }
}

/// A connection from [`Listener::next`].
pub enum Incoming {
    /// It holds one of the port's slots until `pass` is dropped.
    Admitted { reader: Reader, writer: Writer, addr: SocketAddr, pass: OwnedSemaphorePermit },
    /// Every slot is taken: refuse it now.
    Busy { writer: Writer, addr: SocketAddr },
}

/// Accept errors that say the process or the system is out of something (descriptors,
/// buffers): the pending connection stays queued, so retrying at once would only spin.
pub fn out_of_resources(e: &io::Error) -> bool {
    use rustix::io::Errno;
    matches!(Errno::from_io_error(e), Some(Errno::MFILE | Errno::NFILE | Errno::NOBUFS | Errno::NOMEM))
}

impl Listener {
    pub async fn bind(addr: &str) -> io::Result<Self> {
        Ok(Self(TcpListener::bind(addr).await?))
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.0.local_addr()
    }

    pub async fn accept(&self) -> io::Result<(Reader, Writer, SocketAddr)> {
        let (s, addr) = self.0.accept().await?;
        let (r, w) = split(s)?;
        Ok((r, w, addr))
    }

    /// The next connection, admitted through `gate` or marked busy. Out of descriptors, it
    /// backs off under [`Policy::ACCEPT`] between attempts (logged once per spell); other
    /// accept errors concern one connection and are skipped.
    pub async fn next(&self, gate: &Gate) -> Incoming {
        let mut starved: Option<Backoff> = None;
        loop {
            match self.accept().await {
                Ok((reader, writer, addr)) => {
                    if starved.is_some() {
                        tracing::info!("accepting connections again");
                    }
                    return match gate.0.clone().try_acquire_owned() {
                        Ok(pass) => Incoming::Admitted { reader, writer, addr, pass },
                        Err(_) => Incoming::Busy { writer, addr },
                    };
                }
                Err(e) if out_of_resources(&e) => {
                    let backoff = starved.get_or_insert_with(|| {
                        tracing::warn!("accept: {e}; backing off up to {:?} between attempts", Policy::ACCEPT.cap);
                        Backoff::from_os(Policy::ACCEPT)
                    });
                    tokio::time::sleep(backoff.next_wait()).await;
                }
                Err(e) => tracing::debug!("accept: {e}"),
            }
        }
    }
}

fn split(s: TcpStream) -> io::Result<(Reader, Writer)> {
    // Frames are 3 bytes for the paper; Nagle would hold them back for an ACK.
    s.set_nodelay(true)?;
    let (r, w) = s.into_split();
    let reader = Reader { rd: r, buf: Vec::with_capacity(256), read: 0, cap: proto::caps::HANDSHAKE };
    Ok((reader, Writer { wr: w, written: 0 }))
}

pub async fn connect(addr: &str) -> io::Result<(Reader, Writer)> {
    split(TcpStream::connect(addr).await?)
}

/// The most a read adds to a reader's buffer at once.
pub const READ_CHUNK: usize = 64 << 10;

pub struct Reader {
    rd: OwnedReadHalf,
    buf: Vec<u8>,
    read: u64,
    /// The longest message body accepted now; a new connection starts at the handshake's.
    cap: usize,
}

impl Reader {
    /// The longest message body the next messages may have (one of [`proto::caps`]): the
    /// owner raises it once the peer has authenticated, or for a message it knows is large.
    pub fn expect(&mut self, cap: usize) {
        self.cap = cap.min(proto::MAX_MESSAGE);
    }

    /// Buffers until at least `n` bytes are held, growing the buffer only as bytes arrive.
    /// Cancel-safe.
    async fn fill(&mut self, n: usize) -> Result<(), TransportError> {
        while self.buf.len() < n {
            if self.buf.len() == self.buf.capacity() {
                self.buf.reserve((n - self.buf.len()).min(READ_CHUNK));
            }
            let got = self.rd.read_buf(&mut self.buf).await?;
            if got == 0 {
                return Err(TransportError::Closed);
            }
            self.read += got as u64;
        }
        Ok(())
    }

    fn take(&mut self, n: usize) -> Vec<u8> {
        let rest = self.buf.split_off(n);
        std::mem::replace(&mut self.buf, rest)
    }

    /// The next length-prefixed message, prefix included, its length checked against the cap
    /// before any of the body is buffered. Cancel-safe.
    pub async fn prefixed(&mut self) -> Result<Vec<u8>, TransportError> {
        self.fill(4).await?;
        let len = proto::body_len_within(self.buf[..4].try_into().expect("4 bytes buffered"), self.cap)?;
        self.fill(4 + len).await?;
        Ok(self.take(4 + len))
    }

    /// One length-prefixed message. Cancel-safe.
    pub async fn recv<T: DeserializeOwned>(&mut self) -> Result<T, TransportError> {
        let whole = self.prefixed().await?;
        Ok(proto::decode(&whole[4..])?)
    }

    /// One length-prefixed message sealed by the peer's [`proto::Sealer`]. Cancel-safe.
    pub async fn recv_sealed<T: DeserializeOwned>(&mut self, o: &mut proto::Opener) -> Result<T, TransportError> {
        let body = self.recv_body().await?;
        Ok(o.open(&body)?)
    }

    /// One length-prefixed message's body, undecoded. Cancel-safe.
    pub async fn recv_body(&mut self) -> Result<Vec<u8>, TransportError> {
        self.fill(4).await?;
        let len = proto::body_len(self.buf[..4].try_into().expect("4 bytes buffered"))?;
        self.fill(4 + len).await?;
        let mut whole = self.take(4 + len);
        whole.drain(..4);
        Ok(whole)
    }

    pub async fn recv_timeout_body(&mut self, limit: Duration) -> Result<Vec<u8>, TransportError> {
        tokio::time::timeout(limit, self.recv_body()).await.map_err(|_| TransportError::Timeout(limit))?
    }

    pub async fn recv_timeout<T: DeserializeOwned>(&mut self, limit: Duration) -> Result<T, TransportError> {
        tokio::time::timeout(limit, self.recv()).await.map_err(|_| TransportError::Timeout(limit))?
    }

    /// Exactly `len` bytes: one headerless frame. Cancel-safe.
    pub async fn frame(&mut self, len: usize) -> Result<Vec<u8>, TransportError> {
        self.fill(len).await?;
        Ok(self.take(len))
    }

    /// Whatever bytes come next, at most `max`, appended to `out`: the raw stream after a
    /// handshake (bytes already buffered by `recv` come first). Cancel-safe.
    pub async fn read_some(&mut self, out: &mut Vec<u8>, max: usize) -> Result<usize, TransportError> {
        if !self.buf.is_empty() {
            let n = self.buf.len().min(max);
            out.extend(self.buf.drain(..n));
            return Ok(n);
        }
        let mut tmp = [0u8; 4096];
        let n = self.rd.read(&mut tmp[..max.clamp(1, 4096)]).await?;
        if n == 0 {
            return Err(TransportError::Closed);
        }
        self.read += n as u64;
        out.extend_from_slice(&tmp[..n]);
        Ok(n)
    }

    pub fn bytes_read(&self) -> u64 {
        self.read
    }
}

pub struct Writer {
    wr: OwnedWriteHalf,
    written: u64,
}

/// The kernel's view of one connection's send side.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TcpCounters {
    pub bytes_sent: u64,
    pub segs_out: u64,
}

impl Writer {
    /// Writes one length-prefixed message; returns the bytes written.
    pub async fn send<T: Serialize>(&mut self, msg: &T) -> Result<usize, TransportError> {
        let buf = proto::encode(msg);
        self.raw(&buf).await?;
        Ok(buf.len())
    }

    /// Writes one message sealed for the control plane; returns the bytes written.
    pub async fn send_sealed<T: Serialize>(&mut self, s: &mut proto::Sealer, msg: &T) -> Result<usize, TransportError> {
        let buf = s.seal(msg);
        self.raw(&buf).await?;
        Ok(buf.len())
    }

    /// Writes one message if the socket takes all of it now, else nothing: for refusals, which
    /// must never wait on a peer that does not read.
    pub fn try_send<T: Serialize>(&mut self, msg: &T) -> bool {
        let buf = proto::encode(msg);
        match self.wr.try_write(&buf) {
            Ok(n) => {
                self.written += n as u64;
                n == buf.len()
            }
            Err(_) => false,
        }
    }

    /// Writes bytes as they are (a frame, or deliberately malformed input in fault tests).
    pub async fn raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.wr.write_all(bytes).await?;
        self.written += bytes.len() as u64;
        Ok(())
    }

    /// The same socket, for writers that take turns on one thread without waiting on each
    /// other: every write is non-blocking.
    pub fn shared(self) -> SharedWriter {
        SharedWriter { written: std::cell::Cell::new(self.written), wr: self.wr }
    }

    pub fn bytes_written(&self) -> u64 {
        self.written
    }

    pub async fn shutdown(&mut self) {
        let _ = self.wr.shutdown().await;
    }

    /// TCP_INFO's bytes_sent and segs_out for this connection (Linux).
    pub fn tcp_counters(&self) -> Option<TcpCounters> {
        tcp_info(self.wr.as_ref().as_raw_fd())
    }
}

/// A connection's write half shared on one thread (`Rc`): non-blocking writes by whoever has
/// bytes, and a wait for room by whoever holds a backlog.
pub struct SharedWriter {
    wr: OwnedWriteHalf,
    written: std::cell::Cell<u64>,
}

impl SharedWriter {
    /// Writes what the socket takes now: the bytes written (fewer than given, or 0, when full).
    pub fn try_raw(&self, bytes: &[u8]) -> Result<usize, TransportError> {
        match self.wr.try_write(bytes) {
            Ok(n) => {
                self.written.set(self.written.get() + n as u64);
                Ok(n)
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(0),
            Err(e) => Err(e.into()),
        }
    }

    /// Waits until the socket can take bytes again.
    pub async fn writable(&self) -> Result<(), TransportError> {
        Ok(self.wr.writable().await?)
    }

    /// Writes all of `bytes`, waiting for room as needed.
    pub async fn write_all(&self, mut bytes: &[u8]) -> Result<(), TransportError> {
        while !bytes.is_empty() {
            let n = self.try_raw(bytes)?;
            bytes = &bytes[n..];
            if !bytes.is_empty() {
                self.writable().await?;
            }
        }
        Ok(())
    }

    pub fn bytes_written(&self) -> u64 {
        self.written.get()
    }

    pub fn tcp_counters(&self) -> Option<TcpCounters> {
        tcp_info(self.wr.as_ref().as_raw_fd())
    }
}

/// TCP_INFO's bytes_sent and segs_out for a socket (Linux).
fn tcp_info(fd: std::os::fd::RawFd) -> Option<TcpCounters> {
    // SAFETY: rustix has no TCP_INFO option (its sockopt module stops short of it), so this is
    // libc's getsockopt. tcp_info is plain old data; getsockopt writes at most `len` bytes into
    // it, and the fd stays open for the duration of the call because the caller owns the stream.
    unsafe {
        let mut info: libc::tcp_info = std::mem::zeroed();
        let mut len = std::mem::size_of::<libc::tcp_info>() as libc::socklen_t;
        let rc = libc::getsockopt(fd, libc::IPPROTO_TCP, libc::TCP_INFO, &mut info as *mut _ as *mut libc::c_void, &mut len);
        (rc == 0).then_some(TcpCounters { bytes_sent: info.tcpi_bytes_sent, segs_out: info.tcpi_segs_out as u64 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::proto::LinkMsg;

    #[tokio::test]
    async fn messages_and_frames_cross_a_real_socket() {
        let l = Listener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let server = tokio::spawn(async move {
            let (mut r, mut w, _) = l.accept().await.unwrap();
            let m: LinkMsg = r.recv().await.unwrap();
            let f = r.frame(3).await.unwrap();
            w.send(&m).await.unwrap();
            w.raw(&f).await.unwrap();
            (r.bytes_read(), w.tcp_counters())
        });
        let (mut r, mut w) = connect(&addr).await.unwrap();
        let m = LinkMsg::Refused { code: crate::net::proto::Refusal::Busy };
        let n = w.send(&m).await.unwrap();
        w.raw(&[1, 2, 3]).await.unwrap();
        assert_eq!(r.recv::<LinkMsg>().await.unwrap(), m);
        assert_eq!(r.frame(3).await.unwrap(), vec![1, 2, 3]);
        let (read, tcp) = server.await.unwrap();
        assert_eq!(read as usize, n + 3);
        assert!(tcp.unwrap().bytes_sent >= (n + 3) as u64);
        w.shutdown().await;
    }

    #[test]
    fn running_out_of_descriptors_is_told_apart_from_a_failed_connection() {
        use rustix::io::Errno;
        for e in [Errno::MFILE, Errno::NFILE, Errno::NOBUFS, Errno::NOMEM] {
            assert!(out_of_resources(&e.into()), "{e}");
        }
        for e in [Errno::CONNABORTED, Errno::PERM, Errno::PROTO] {
            assert!(!out_of_resources(&e.into()), "{e}");
        }
    }

    #[tokio::test]
    async fn a_full_gate_marks_connections_busy_until_a_slot_frees() {
        let l = Listener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let gate = Gate::new(1);
        let (_a, _b) = (connect(&addr).await.unwrap(), connect(&addr).await.unwrap());
        let Incoming::Admitted { pass, .. } = l.next(&gate).await else { panic!("the first takes the slot") };
        assert!(matches!(l.next(&gate).await, Incoming::Busy { .. }));
        drop(pass);
        let _c = connect(&addr).await.unwrap();
        assert!(matches!(l.next(&gate).await, Incoming::Admitted { .. }));
    }

    #[tokio::test]
    async fn a_lying_length_prefix_is_refused_without_allocating() {
        let l = Listener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap().to_string();
        tokio::spawn(async move {
            let (_r, mut w) = connect(&addr).await.unwrap();
            w.raw(&[0xff, 0xff, 0xff, 0xff, 1, 2]).await.unwrap();
            tokio::time::sleep(Duration::from_millis(200)).await;
        });
        let (mut r, _w, _) = l.accept().await.unwrap();
        assert!(matches!(r.recv::<LinkMsg>().await, Err(TransportError::Proto(ProtoError::TooLong { .. }))));
    }

    #[tokio::test]
    async fn the_cap_is_what_the_reader_expects_and_the_buffer_grows_with_the_bytes() {
        let l = Listener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let body = vec![7u8; 8 * READ_CHUNK];
        let sent = body.clone();
        tokio::spawn(async move {
            let (_r, mut w) = connect(&addr).await.unwrap();
            // Over the handshake cap: refused on the prefix alone.
            w.raw(&(proto::caps::HANDSHAKE as u32 + 1).to_be_bytes()).await.unwrap();
            let (_r2, mut w2) = connect(&addr).await.unwrap();
            let mut m = (sent.len() as u32).to_be_bytes().to_vec();
            m.extend(&sent);
            w2.raw(&m[..4 + READ_CHUNK / 2]).await.unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
            w2.raw(&m[4 + READ_CHUNK / 2..]).await.unwrap();
            tokio::time::sleep(Duration::from_millis(500)).await;
        });
        let (mut r, _w, _) = l.accept().await.unwrap();
        let e = r.prefixed().await.unwrap_err();
        assert!(matches!(e, TransportError::Proto(ProtoError::TooLong { cap: proto::caps::HANDSHAKE, .. })), "{e}");
        let (mut r2, _w2, _) = l.accept().await.unwrap();
        r2.expect(proto::caps::AUTHENTICATED);
        // Announced 8 chunks, half a chunk arrived: the buffer holds what came, not what was announced.
        let half = tokio::time::timeout(Duration::from_millis(50), r2.prefixed());
        assert!(half.await.is_err(), "the message is not complete yet");
        assert!(r2.buf.capacity() < 2 * READ_CHUNK, "capacity {} before the bytes came", r2.buf.capacity());
        assert_eq!(&r2.prefixed().await.unwrap()[4..], &body[..]);
    }
}
