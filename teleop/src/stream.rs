//! What the three byte-stream devices share: draining a non-blocking reader, reassembling its
//! fixed-size records, and the error rules of [`Device::poll`] (an error after good data is
//! deferred to the next poll; the first error is sticky).
//!
//! A device keeps a [`Link`] (its reader, its name, the inputs, the presses and the error
//! state) and implements [`Stream`]: how its stream is cut into records and what one record
//! does. Every [`Stream`] is a [`Device`].

use std::io;

use awm_core::Timestamp;

use crate::{Buttons, Device, DeviceError, Inputs};

/// The largest record a [`Wire`] may name.
const MAX_RECORD: usize = 32;

/// The largest chunk a [`Wire`] may name.
const MAX_CHUNK: usize = 2048;

/// How a device's byte stream is read and cut.
#[derive(Debug, Clone, Copy)]
pub struct Wire {
    /// Bytes asked for per read; a shorter read ends the poll.
    pub chunk: usize,
    /// Bytes in one record (at most 32).
    pub record: usize,
    /// The record kind, for [`DeviceError::Truncated`].
    pub record_name: &'static str,
    /// What [`DeviceError::Disconnected`] says when the stream ends between records.
    pub end: &'static str,
}

/// A byte-stream device's reader and the state every such device keeps.
#[derive(Debug)]
pub struct Link<R> {
    pub(crate) reader: R,
    pub(crate) who: String,
    pub(crate) inputs: Inputs,
    pub(crate) presses: Buttons,
    partial: [u8; MAX_RECORD],
    have: usize,
    pending: Option<DeviceError>,
    failed: bool,
}

impl<R> Link<R> {
    /// A link reading `reader`, named `who` in messages.
    pub(crate) fn new(reader: R, who: String) -> Self {
        Self {
            reader,
            who,
            inputs: Inputs::default(),
            presses: Buttons::new(),
            partial: [0; MAX_RECORD],
            have: 0,
            pending: None,
            failed: false,
        }
    }

    fn disconnected(&self, why: impl Into<String>) -> DeviceError {
        DeviceError::Disconnected {
            device: self.who.clone(),
            why: why.into(),
        }
    }
}

/// A device fed by a non-blocking byte stream of fixed-size records.
pub trait Stream {
    /// What the bytes come from.
    type Reader: io::Read;
    /// How the stream is read and cut.
    const WIRE: Wire;
    /// The link.
    fn link(&self) -> &Link<Self::Reader>;
    /// The link, mutably.
    fn link_mut(&mut self) -> &mut Link<Self::Reader>;
    /// Folds one complete record (`WIRE.record` bytes) read at `now`; true when it completed
    /// a report.
    fn record(&mut self, rec: &[u8], now: Timestamp) -> bool;
    /// Runs after the stream is drained, reports or not; true when it changed the inputs.
    fn settle(&mut self, _now: Timestamp) -> bool {
        false
    }
}

/// The [`Stream::link`] and [`Stream::link_mut`] of a device that keeps its [`Link`] in a field
/// `link`; the argument is the reader's type.
macro_rules! link_in_field {
    ($reader:ty) => {
        fn link(&self) -> &$crate::stream::Link<$reader> {
            &self.link
        }

        fn link_mut(&mut self) -> &mut $crate::stream::Link<$reader> {
            &mut self.link
        }
    };
}
pub(crate) use link_in_field;

impl<S: Stream> Device for S {
    fn poll(&mut self, now: Timestamp) -> Result<bool, DeviceError> {
        poll(self, now)
    }

    fn inputs(&self) -> &Inputs {
        &self.link().inputs
    }

    fn take_presses(&mut self) -> Buttons {
        std::mem::take(&mut self.link_mut().presses)
    }

    fn describe(&self) -> &str {
        &self.link().who
    }
}

fn poll<S: Stream>(s: &mut S, now: Timestamp) -> Result<bool, DeviceError> {
    let w = const {
        assert!(S::WIRE.chunk > 0 && S::WIRE.chunk <= MAX_CHUNK);
        assert!(S::WIRE.record > 0 && S::WIRE.record <= MAX_RECORD);
        S::WIRE
    };
    let link = s.link_mut();
    if let Some(e) = link.pending.take() {
        link.failed = true;
        return Err(e);
    }
    if link.failed {
        return Err(link.disconnected("already disconnected"));
    }
    let mut fed = false;
    let mut buf = [0u8; MAX_CHUNK];
    let chunk = &mut buf[..w.chunk];
    let err = loop {
        match read_available(&mut s.link_mut().reader, chunk) {
            Ok((n, eof)) => {
                let mut bytes = &chunk[..n];
                while !bytes.is_empty() {
                    let link = s.link_mut();
                    let take = (w.record - link.have).min(bytes.len());
                    link.partial[link.have..link.have + take].copy_from_slice(&bytes[..take]);
                    link.have += take;
                    bytes = &bytes[take..];
                    if link.have == w.record {
                        link.have = 0;
                        let rec = link.partial;
                        fed |= s.record(&rec[..w.record], now);
                    }
                }
                if eof {
                    let link = s.link();
                    break Some(if link.have > 0 {
                        DeviceError::Truncated {
                            device: link.who.clone(),
                            record: w.record_name,
                            have: link.have,
                            need: w.record,
                        }
                    } else {
                        link.disconnected(w.end)
                    });
                }
                if n < chunk.len() {
                    break None;
                }
            }
            Err(e) if is_gone(&e) => break Some(s.link().disconnected(e.to_string())),
            Err(source) => {
                break Some(DeviceError::Read {
                    device: s.link().who.clone(),
                    source,
                });
            }
        }
    };
    let changed = s.settle(now);
    let link = s.link_mut();
    if fed {
        link.inputs.last_report = Some(now);
    }
    match err {
        Some(e) if fed => {
            link.pending = Some(e);
            Ok(true)
        }
        Some(e) => {
            link.failed = true;
            Err(e)
        }
        None => Ok(fed || changed),
    }
}

/// Reads from `r` into `buf` until it would block, retrying on `EINTR`. Returns the bytes read
/// and whether the stream ended (`read` returned 0).
fn read_available(r: &mut impl io::Read, buf: &mut [u8]) -> Result<(usize, bool), io::Error> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => return Ok((n, true)),
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
            Err(e) => {
                if n > 0 {
                    // Deliver what was read; the error recurs on the next read.
                    break;
                }
                return Err(e);
            }
        }
    }
    Ok((n, false))
}

/// Whether an I/O error means the peer or device went away.
fn is_gone(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::ECONNRESET | libc::ENODEV | libc::EPIPE | libc::ENOTCONN | libc::EIO)
    ) || matches!(
        e.kind(),
        io::ErrorKind::ConnectionReset
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::NotConnected
            | io::ErrorKind::UnexpectedEof
    )
}
