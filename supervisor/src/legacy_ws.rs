//! The live view's front door: it takes the WebSocket connections on the address the user asked
//! for and hands each to the Foxglove SDK's server behind it, so that clients of the legacy
//! subprotocol `foxglove.websocket.v1` are served too.
//!
//! `foxglove.websocket.v1` is the subprotocol of the protocol's own reference client
//! (`@foxglove/ws-protocol`), of Lichtblick and of Foxglove Studio releases before the SDK.
//! The SDK's server negotiates only its own names, `foxglove.sdk.v1` and `foxglove.sdk.v1.1`,
//! and answers any other with HTTP 400; it has no setting for another name. `foxglove.sdk.v1`
//! is the same protocol renamed (the same JSON operations and binary opcodes, schemas inline
//! in each advertisement; `v1.1` moved them to a table), so a legacy client is served by
//! renaming the subprotocol in the two handshake headers and passing every byte after them
//! through unchanged. No crate does that renaming (a WebSocket proxy terminates the protocol);
//! it is written here, on blocking sockets with a thread per connection, for the handful of
//! viewers a run has. A client that offers an SDK name is passed through as it is.

use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

/// The legacy subprotocol.
pub const LEGACY: &str = "foxglove.websocket.v1";
/// What it is renamed to for the SDK's server: the same protocol.
const SDK_V1: &str = "foxglove.sdk.v1";
/// The subprotocol names the SDK's server negotiates itself.
const SDK_NAMES: [&str; 2] = ["foxglove.sdk.v1", "foxglove.sdk.v1.1"];
/// The largest HTTP head a handshake may have.
const MAX_HEAD: usize = 16 * 1024;
/// How long a handshake may take, each way.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// The front door of a run's live server: accepts on its address until dropped.
#[derive(Debug)]
pub struct Front {
    address: SocketAddr,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
}

impl Front {
    /// Listens on `addr` (port 0: any free port) and passes each connection to the server at
    /// `backend`. Fails as binding `addr` fails (a port in use).
    pub fn start(addr: SocketAddr, backend: SocketAddr) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        let address = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let accept = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("live-front".into())
                .spawn(move || {
                    for client in listener.incoming() {
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let Ok(client) = client else { continue };
                        let _ = std::thread::Builder::new()
                            .name("live-client".into())
                            .spawn(move || {
                                if let Err(e) = serve(client, backend) {
                                    eprintln!("rig: live view: a client's connection: {e}");
                                }
                            });
                    }
                })?
        };
        Ok(Self {
            address,
            stop,
            accept: Some(accept),
        })
    }

    /// The address it listens on.
    pub fn address(&self) -> SocketAddr {
        self.address
    }
}

impl Drop for Front {
    /// Stops accepting (the connections open end with the server behind them).
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // wakes the accepting thread, which then sees the flag
        let _ = TcpStream::connect_timeout(&self.address, Duration::from_millis(200));
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

/// One client: the handshake with the subprotocol renamed where it is the legacy one, then
/// every byte passed through both ways until either side closes.
fn serve(mut client: TcpStream, backend: SocketAddr) -> io::Result<()> {
    client.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    let (head, rest) = read_head(&mut client)?;
    let (head, legacy) = rename_offer(&head);
    let mut server = TcpStream::connect_timeout(&backend, HANDSHAKE_TIMEOUT)?;
    server.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    server.set_nodelay(true)?;
    client.set_nodelay(true)?;
    server.write_all(head.as_bytes())?;
    server.write_all(&rest)?;
    let (answer, rest) = read_head(&mut server)?;
    let answer = if legacy {
        rename_answer(&answer)
    } else {
        answer
    };
    client.write_all(answer.as_bytes())?;
    client.write_all(&rest)?;
    client.set_read_timeout(None)?;
    server.set_read_timeout(None)?;
    let (mut c_in, mut s_out) = (client.try_clone()?, server.try_clone()?);
    let upstream = std::thread::Builder::new()
        .name("live-client-up".into())
        .spawn(move || {
            let _ = io::copy(&mut c_in, &mut s_out);
            let _ = s_out.shutdown(Shutdown::Both);
        })?;
    let _ = io::copy(&mut server, &mut client);
    let _ = client.shutdown(Shutdown::Both);
    let _ = server.shutdown(Shutdown::Both);
    let _ = upstream.join();
    Ok(())
}

/// Reads an HTTP head (up to and with its blank line) from `s`; returns it and what came
/// after it in the same reads.
fn read_head(s: &mut TcpStream) -> io::Result<(String, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            let head = String::from_utf8(buf)
                .map_err(|_| io::Error::new(io::ErrorKind::InvalidData, "a head not in UTF-8"))?;
            return Ok((head, rest));
        }
        if buf.len() > MAX_HEAD {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("an HTTP head over {MAX_HEAD} bytes"),
            ));
        }
        let n = s.read(&mut chunk)?;
        if n == 0 {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "closed before the end of its HTTP head",
            ));
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// The request head with the legacy subprotocol offered as the SDK's `foxglove.sdk.v1`, and
/// whether it was renamed: only where the client offers the legacy name and none of the SDK's.
fn rename_offer(head: &str) -> (String, bool) {
    let offered: Vec<String> = protocol_values(head)
        .flat_map(|v| {
            v.split(',')
                .map(|t| t.trim().to_owned())
                .collect::<Vec<_>>()
        })
        .collect();
    let legacy = offered.iter().any(|t| t == LEGACY)
        && !offered.iter().any(|t| SDK_NAMES.contains(&t.as_str()));
    if !legacy {
        return (head.to_owned(), false);
    }
    let head = map_protocol_lines(head, |value| {
        value
            .split(',')
            .map(|t| if t.trim() == LEGACY { SDK_V1 } else { t.trim() })
            .collect::<Vec<_>>()
            .join(", ")
    });
    (head, true)
}

/// The response head with the SDK's `foxglove.sdk.v1` answered as the legacy name.
fn rename_answer(head: &str) -> String {
    map_protocol_lines(head, |value| {
        if value.trim() == SDK_V1 {
            LEGACY.to_owned()
        } else {
            value.to_owned()
        }
    })
}

/// Whether `line` is a `Sec-WebSocket-Protocol` header; its value if so.
fn protocol_value(line: &str) -> Option<&str> {
    let (name, value) = line.split_once(':')?;
    name.trim()
        .eq_ignore_ascii_case("sec-websocket-protocol")
        .then_some(value)
}

fn protocol_values(head: &str) -> impl Iterator<Item = &str> {
    head.split("\r\n").filter_map(protocol_value)
}

/// `head` with each `Sec-WebSocket-Protocol` header's value replaced by `f` of it.
fn map_protocol_lines(head: &str, f: impl Fn(&str) -> String) -> String {
    head.split("\r\n")
        .map(|line| match protocol_value(line) {
            Some(value) => format!("Sec-WebSocket-Protocol: {}", f(value)),
            None => line.to_owned(),
        })
        .collect::<Vec<_>>()
        .join("\r\n")
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const REQUEST: &str = "GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nUpgrade: websocket\r\n\
        Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\
        Sec-WebSocket-Version: 13\r\nsec-websocket-protocol: foxglove.websocket.v1\r\n\r\n";

    #[test]
    fn the_legacy_offer_is_renamed_and_nothing_else() {
        let (head, legacy) = rename_offer(REQUEST);
        assert!(legacy);
        assert_eq!(
            head,
            REQUEST.replace(
                "sec-websocket-protocol: foxglove.websocket.v1",
                "Sec-WebSocket-Protocol: foxglove.sdk.v1"
            )
        );
        // a client that offers an SDK name too is left to the SDK's choice
        let both = REQUEST.replace(
            "foxglove.websocket.v1",
            "foxglove.websocket.v1, foxglove.sdk.v1.1",
        );
        assert_eq!(rename_offer(&both), (both.clone(), false));
        // and one without any subprotocol is passed as it came (the SDK refuses it)
        let none = REQUEST.replace("sec-websocket-protocol: foxglove.websocket.v1\r\n", "");
        assert_eq!(rename_offer(&none), (none.clone(), false));
    }

    #[test]
    fn the_answer_names_the_subprotocol_the_client_offered() {
        let answer = "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n\
            sec-websocket-protocol: foxglove.sdk.v1\r\n\r\n";
        assert_eq!(
            rename_answer(answer),
            answer.replace(
                "sec-websocket-protocol: foxglove.sdk.v1",
                "Sec-WebSocket-Protocol: foxglove.websocket.v1"
            )
        );
    }
}
