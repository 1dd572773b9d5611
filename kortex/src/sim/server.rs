//! The network side: the TCP accept loop (with the connection slots), one thread per TCP
//! connection, the UDP loop, and the handling of one frame up to the RPC dispatch (PING, header
//! and session checks, the response frame).

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prost::Message;

use super::dispatch::{Refusal, proto, serve};
use super::kinematics::advance;
use super::notify::{Outgoing, flush};
use super::session::{
    Connection, Peer, close_sessionless, create_session, drop_connection, eviction_candidate,
    lock_writer,
};
use super::{MAX_TCP_CONNECTIONS, Shared, lock};
use crate::codes::{frame_type, rpc, service, sub_code};
use crate::frame::{self, Frame, FrameDecoder, FrameError, HeaderFields};
use crate::messages as wire;

/// Read timeout of the sockets, so the threads notice a shutdown.
pub(super) const POLL: Duration = Duration::from_millis(20);

fn response(req: &HeaderFields, session: u16, result: Result<Vec<u8>, Refusal>) -> Frame {
    let mut h = HeaderFields {
        version: 1,
        frame_type: frame_type::RESPONSE,
        device_id: req.device_id,
        session_id: session,
        message_id: req.message_id,
        service_version: req.service_version,
        uid: req.uid,
        ..HeaderFields::default()
    };
    match result {
        Ok(payload) => Frame::new(h, payload),
        Err(r) => {
            h.error_code = r.code as u8;
            h.error_sub_code = r.sub as u16;
            let e = wire::ErrorInfo {
                error_code: r.code,
                error_sub_code: r.sub,
                error_sub_string: r.text,
            };
            Frame::new(h, e.encode_to_vec())
        }
    }
}

fn service_known(service_id: u16) -> bool {
    matches!(
        service_id,
        service::SESSION | service::BASE | service::BASE_CYCLIC | service::CONTROL_CONFIG
    )
}

/// Handles one decoded frame from `peer`; returns the response (if any) and notifications.
fn handle_frame(shared: &Shared, peer: Peer, frame: Frame) -> (Option<Frame>, Outgoing) {
    let h = frame.fields();
    if h.frame_type == frame_type::PING && h.version == 1 {
        let mut pong = frame.clone();
        let mut f = h;
        f.frame_type = frame_type::PONG;
        pong.header = Some(f.pack());
        return (Some(pong), Vec::new());
    }
    if h.frame_type != frame_type::REQUEST {
        return (None, Vec::new()); // not a request: ignored
    }
    let now = Instant::now();
    let mut st = lock(&shared.state);
    advance(&mut st, now);
    st.requests += 1;
    let mut out = Vec::new();
    // Any frame on a valid session counts as activity, even a refused one.
    let session_ok = match st.sessions.get_mut(&h.session_id) {
        Some(s) if s.peer == peer && !s.disconnected && h.session_id != 0 => {
            s.last_rx = now;
            s.connection_timed_out = false;
            true
        }
        _ => false,
    };
    if shared.unresponsive.load(Ordering::SeqCst) {
        return (None, Vec::new());
    }
    let mut session = h.session_id;
    let result = (|| -> Result<Vec<u8>, Refusal> {
        if h.version != 1 {
            return Err(proto(
                sub_code::INCOMPATIBLE_HEADER_VERSION,
                format!("header version {} (only 1 exists)", h.version),
            ));
        }
        if h.device_id != 0 {
            return Err(proto(
                sub_code::INVALID_DEVICE,
                format!(
                    "device id {}: the simulator has no bridged devices",
                    h.device_id
                ),
            ));
        }
        if h.uid == rpc::CREATE_SESSION {
            let (id, payload) = create_session(shared, &mut st, peer, &frame.payload, now)?;
            session = id;
            return Ok(payload);
        }
        if !session_ok {
            return Err(proto(
                sub_code::INVALID_SESSION,
                format!("session {} is not open on this connection", h.session_id),
            ));
        }
        if !service_known(h.service_id()) {
            return Err(proto(
                sub_code::UNSUPPORTED_SERVICE,
                format!("service {} is not served", h.service_id()),
            ));
        }
        if matches!(peer, Peer::Udp(_))
            && !matches!(h.service_id(), service::SESSION | service::BASE_CYCLIC)
        {
            return Err(proto(
                sub_code::UNSUPPORTED_SERVICE,
                format!("service {} is not served on UDP", h.service_id()),
            ));
        }
        serve(
            shared,
            &mut st,
            peer,
            h.session_id,
            h.uid,
            &frame.payload,
            &mut out,
        )
    })();
    drop(st);
    (Some(response(&h, session, result)), out)
}

pub(super) fn accept_loop(
    shared: &Arc<Shared>,
    listener: &TcpListener,
    threads: &Mutex<Vec<JoinHandle<()>>>,
) {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let Ok(stream) = stream else {
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        let peer = stream
            .peer_addr()
            .map(|a| a.to_string())
            .unwrap_or_default();
        let conn_id = {
            let mut st = lock(&shared.state);
            let now = Instant::now();
            if st.connections.len() >= MAX_TCP_CONNECTIONS {
                // Keep the newcomer if an idle (session-less or timed-out) connection can make
                // room: an idle client must not lock every other one out (a Kinova client and
                // awm-arm connect and create their session at once).
                close_sessionless(shared, &mut st, now);
                if st.connections.len() >= MAX_TCP_CONNECTIONS {
                    match eviction_candidate(&st, now) {
                        Some(id) => {
                            drop_connection(&mut st, id);
                            st.idle_connections_closed += 1;
                        }
                        None => {
                            st.connections_refused += 1;
                            let _ = stream.shutdown(Shutdown::Both);
                            continue;
                        }
                    }
                }
            }
            let Ok(w) = stream.try_clone() else { continue };
            let _ = stream.set_nodelay(true);
            let _ = w.set_write_timeout(Some(Duration::from_secs(1)));
            let id = st.next_connection;
            st.next_connection += 1;
            st.connections.insert(
                id,
                Connection {
                    writer: Arc::new(Mutex::new(w)),
                    info: peer,
                    next_handle: 1,
                    sessionless_since: Some(now),
                },
            );
            id
        };
        let shared2 = shared.clone();
        let handle = std::thread::spawn(move || connection_loop(&shared2, stream, conn_id));
        let mut t = threads.lock().unwrap_or_else(|p| p.into_inner());
        t.retain(|h| !h.is_finished());
        t.push(handle);
    }
}

fn connection_loop(shared: &Shared, mut stream: TcpStream, conn_id: u32) {
    let _ = stream.set_read_timeout(Some(POLL));
    let writer = lock(&shared.state)
        .connections
        .get(&conn_id)
        .map(|c| c.writer.clone());
    let mut decoder = FrameDecoder::new(shared.config.max_frame_len);
    let mut buf = vec![0u8; 64 * 1024];
    'outer: while !shared.stop.load(Ordering::SeqCst) {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => decoder.push(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
            Err(e) if e.kind() == ErrorKind::Interrupted => continue,
            Err(_) => break,
        }
        loop {
            match decoder.next_frame() {
                Ok(Some(frame)) => {
                    let (resp, out) = handle_frame(shared, Peer::Tcp(conn_id), frame);
                    if let (Some(resp), Some(w)) = (resp, &writer)
                        && let Ok(bytes) = frame::encode_tcp(&resp)
                        && lock_writer(w).write_all(&bytes).is_err()
                    {
                        break 'outer;
                    }
                    flush(out);
                }
                Ok(None) => break,
                Err(FrameError::Undecodable { .. } | FrameError::PayloadTooLarge { .. }) => {
                    // No usable message id: the frame is dropped, the stream is still in sync.
                }
                Err(_) => break 'outer, // lost synchronisation: close
            }
        }
    }
    let _ = stream.shutdown(Shutdown::Both);
    let mut st = lock(&shared.state);
    st.connections.remove(&conn_id);
    for s in st.sessions.values_mut() {
        if s.peer == Peer::Tcp(conn_id) {
            s.disconnected = true;
        }
    }
}

pub(super) fn udp_loop(shared: &Shared, socket: &UdpSocket) {
    let mut buf = vec![0u8; frame::MAX_UDP_DATAGRAM + 1];
    while !shared.stop.load(Ordering::SeqCst) {
        let (n, from) = match socket.recv_from(&mut buf) {
            Ok(x) => x,
            Err(_) => continue,
        };
        let Ok(frame) = frame::decode_udp(&buf[..n]) else {
            continue; // undecodable: no usable id, dropped
        };
        let (resp, _) = handle_frame(shared, Peer::Udp(from), frame);
        if let Some(resp) = resp
            && let Ok(bytes) = frame::encode_udp(&resp)
        {
            let _ = socket.send_to(&bytes, from);
        }
    }
}
