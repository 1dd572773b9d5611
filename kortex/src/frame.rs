//! Frames and their envelopes (PROTOCOL.md section 2).
//!
//! A [`Frame`] is the protobuf message `Kinova.Api.Frame`; its [`Header`] holds four packed
//! 32-bit words, read and written through [`HeaderFields`]. On TCP each frame is preceded by
//! the 8-byte [`MAGIC`] and a big-endian length ([`encode_tcp`], [`FrameDecoder`]); on UDP a
//! datagram is one bare frame ([`encode_udp`], [`decode_udp`]).
//!
//! The decoder never trusts a length field for allocation: it caps the frame length
//! ([`MAX_FRAME_LEN`] or a smaller configured cap) and grows its buffer only with bytes that
//! actually arrived.

use prost::Message;

use crate::codes::frame_type;

/// The 8 bytes that start every TCP message: BEL `x` `E` `t` `R` `o` `K` BEL.
pub const MAGIC: [u8; 8] = [0x07, 0x78, 0x45, 0x74, 0x52, 0x6f, 0x4b, 0x07];

/// Length of the TCP prefix (magic + big-endian length).
pub const TCP_PREFIX_LEN: usize = 12;

/// Largest payload `payload_info` can describe (24 bits).
pub const MAX_PAYLOAD_LEN: usize = (1 << 24) - 1;

/// Largest serialized frame this crate accepts: the largest payload plus the largest header
/// (4 × 5 bytes + 2) and the payload's key and length (1 + 4 bytes).
pub const MAX_FRAME_LEN: usize = MAX_PAYLOAD_LEN + 22 + 5;

/// Largest UDP datagram the reference clients send or accept.
pub const MAX_UDP_DATAGRAM: usize = 65507;

/// `Kinova.Api.Header`: four fixed32 bit fields.
#[derive(Clone, Copy, PartialEq, Eq, Hash, prost::Message)]
pub struct Header {
    /// Version, frame type, device id, error code and sub-code.
    #[prost(fixed32, tag = "1")]
    pub frame_info: u32,
    /// Session id and message id (or notification handle).
    #[prost(fixed32, tag = "2")]
    pub message_info: u32,
    /// Service version, service id and function id.
    #[prost(fixed32, tag = "3")]
    pub service_info: u32,
    /// Reserved byte and payload length.
    #[prost(fixed32, tag = "4")]
    pub payload_info: u32,
}

/// `Kinova.Api.Frame`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct Frame {
    /// Routing and status.
    #[prost(message, optional, tag = "1")]
    pub header: Option<Header>,
    /// Serialized request, response, error or notification body.
    #[prost(bytes = "vec", tag = "2")]
    pub payload: Vec<u8>,
}

/// The unpacked content of a [`Header`] (the payload length is derived from the payload).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HeaderFields {
    /// Header version, 1 for every frame this crate writes.
    pub version: u8,
    /// Frame type (see [`crate::codes::frame_type`]).
    pub frame_type: u8,
    /// Device id, 0 for the base.
    pub device_id: u8,
    /// Error code (4 bits).
    pub error_code: u8,
    /// Error sub-code (12 bits).
    pub error_sub_code: u16,
    /// Session id.
    pub session_id: u16,
    /// Message id, or the notification handle in notifications.
    pub message_id: u16,
    /// Service version, 1 for every service here.
    pub service_version: u8,
    /// Function uid, `(service_id << 16) | rpc_id` (28 bits used).
    pub uid: u32,
    /// Payload length from `payload_info` (24 bits).
    pub payload_len: u32,
}

impl HeaderFields {
    /// Fields of a version-1 frame of `frame_type` for `uid`, everything else 0.
    pub fn new(frame_type: u8, session_id: u16, message_id: u16, uid: u32) -> Self {
        Self {
            version: 1,
            frame_type,
            session_id,
            message_id,
            service_version: 1,
            uid,
            ..Self::default()
        }
    }

    /// Service id (12 bits of `service_info`).
    pub fn service_id(&self) -> u16 {
        ((self.uid >> 16) & 0x0fff) as u16
    }

    /// RPC (function) id.
    pub fn rpc_id(&self) -> u16 {
        (self.uid & 0xffff) as u16
    }

    /// Packs the fields into the four header words.
    pub fn pack(&self) -> Header {
        Header {
            frame_info: (u32::from(self.version & 0xf) << 28)
                | (u32::from(self.frame_type & 0xf) << 24)
                | (u32::from(self.device_id) << 16)
                | (u32::from(self.error_code & 0xf) << 12)
                | u32::from(self.error_sub_code & 0x0fff),
            message_info: (u32::from(self.session_id) << 16) | u32::from(self.message_id),
            service_info: (u32::from(self.service_version & 0xf) << 28) | (self.uid & 0x0fff_ffff),
            payload_info: self.payload_len & 0x00ff_ffff,
        }
    }

    /// Unpacks the four header words (absent words are 0).
    pub fn unpack(h: &Header) -> Self {
        Self {
            version: (h.frame_info >> 28) as u8,
            frame_type: ((h.frame_info >> 24) & 0xf) as u8,
            device_id: ((h.frame_info >> 16) & 0xff) as u8,
            error_code: ((h.frame_info >> 12) & 0xf) as u8,
            error_sub_code: (h.frame_info & 0x0fff) as u16,
            session_id: (h.message_info >> 16) as u16,
            message_id: (h.message_info & 0xffff) as u16,
            service_version: (h.service_info >> 28) as u8,
            uid: h.service_info & 0x0fff_ffff,
            payload_len: h.payload_info & 0x00ff_ffff,
        }
    }
}

impl Frame {
    /// A frame with `fields` and `payload`; `payload_info` is set from the payload's length.
    pub fn new(mut fields: HeaderFields, payload: Vec<u8>) -> Self {
        fields.payload_len = payload.len().min(MAX_PAYLOAD_LEN) as u32;
        Self {
            header: Some(fields.pack()),
            payload,
        }
    }

    /// A request frame.
    pub fn request(session_id: u16, message_id: u16, uid: u32, payload: Vec<u8>) -> Self {
        Self::new(
            HeaderFields::new(frame_type::REQUEST, session_id, message_id, uid),
            payload,
        )
    }

    /// The unpacked header (an absent header reads as all zeros).
    pub fn fields(&self) -> HeaderFields {
        HeaderFields::unpack(&self.header.unwrap_or_default())
    }
}

/// What can go wrong while decoding frames. `BadMagic`, `TooLarge` and `ZeroLength` on TCP mean
/// the stream lost synchronisation: the only safe recovery is to close the connection.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The 8 bytes at a message boundary are not the magic.
    #[error("bad magic at a TCP message boundary: {found:02x?}")]
    BadMagic {
        /// The bytes found instead.
        found: [u8; 8],
    },
    /// The length prefix exceeds the cap.
    #[error("frame length {len} exceeds the cap of {max} bytes")]
    TooLarge {
        /// The announced length.
        len: usize,
        /// The cap in force.
        max: usize,
    },
    /// The length prefix is 0 (a frame always has a header).
    #[error("frame length 0 (a frame always has a header)")]
    ZeroLength,
    /// The frame bytes are not a valid protobuf `Frame`. The stream is still in sync.
    #[error("frame of {len} bytes does not decode as a Kinova.Api.Frame: {reason}")]
    Undecodable {
        /// Length of the undecodable frame.
        len: usize,
        /// The protobuf decoder's message.
        reason: String,
    },
    /// The frame has a payload larger than `payload_info` can describe.
    #[error("payload of {len} bytes exceeds the protocol limit of {MAX_PAYLOAD_LEN} bytes")]
    PayloadTooLarge {
        /// The payload length.
        len: usize,
    },
}

impl FrameError {
    /// Whether the TCP stream is unusable after this error (close the connection).
    pub fn is_fatal(&self) -> bool {
        matches!(
            self,
            Self::BadMagic { .. } | Self::TooLarge { .. } | Self::ZeroLength
        )
    }
}

/// Serializes `frame` as a complete TCP message (magic, big-endian length, frame), ready for a
/// single socket write.
pub fn encode_tcp(frame: &Frame) -> Result<Vec<u8>, FrameError> {
    if frame.payload.len() > MAX_PAYLOAD_LEN {
        return Err(FrameError::PayloadTooLarge {
            len: frame.payload.len(),
        });
    }
    let len = frame.encoded_len();
    let mut out = Vec::with_capacity(TCP_PREFIX_LEN + len);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&(len as u32).to_be_bytes());
    frame
        .encode(&mut out)
        .expect("a Vec grows to hold any encoding");
    Ok(out)
}

/// Serializes `frame` as one UDP datagram (the bare frame).
pub fn encode_udp(frame: &Frame) -> Result<Vec<u8>, FrameError> {
    let out = frame.encode_to_vec();
    if out.len() > MAX_UDP_DATAGRAM {
        return Err(FrameError::TooLarge {
            len: out.len(),
            max: MAX_UDP_DATAGRAM,
        });
    }
    Ok(out)
}

/// Decodes one UDP datagram as a frame.
pub fn decode_udp(datagram: &[u8]) -> Result<Frame, FrameError> {
    if datagram.len() > MAX_UDP_DATAGRAM {
        return Err(FrameError::TooLarge {
            len: datagram.len(),
            max: MAX_UDP_DATAGRAM,
        });
    }
    decode_frame_bytes(datagram)
}

fn decode_frame_bytes(bytes: &[u8]) -> Result<Frame, FrameError> {
    let frame = Frame::decode(bytes).map_err(|e| FrameError::Undecodable {
        len: bytes.len(),
        reason: e.to_string(),
    })?;
    if frame.payload.len() > MAX_PAYLOAD_LEN {
        return Err(FrameError::PayloadTooLarge {
            len: frame.payload.len(),
        });
    }
    Ok(frame)
}

/// Incremental TCP stream decoder: push bytes as they arrive, pull complete frames.
///
/// Memory is bounded by the cap plus one read's worth of bytes: the announced length is checked
/// against the cap before anything is reserved, and the buffer only ever holds received bytes.
#[derive(Debug)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    start: usize,
    max_frame_len: usize,
    poisoned: Option<FrameError>,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new(MAX_FRAME_LEN)
    }
}

impl FrameDecoder {
    /// A decoder that refuses frames longer than `max_frame_len` (clamped to [`MAX_FRAME_LEN`]).
    pub fn new(max_frame_len: usize) -> Self {
        Self {
            buf: Vec::new(),
            start: 0,
            max_frame_len: max_frame_len.min(MAX_FRAME_LEN),
            poisoned: None,
        }
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.poisoned.is_some() {
            return;
        }
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > 4096 && self.start * 2 > self.buf.len() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes received but not yet consumed as frames.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// The next complete frame, `Ok(None)` if more bytes are needed. After a fatal error
    /// ([`FrameError::is_fatal`]) every later call returns the same error. An
    /// [`FrameError::Undecodable`] frame is consumed; the next call goes on with the stream.
    pub fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        if let Some(e) = &self.poisoned {
            return Err(e.clone());
        }
        let avail = &self.buf[self.start..];
        if avail.len() < TCP_PREFIX_LEN {
            // Check the magic as early as possible, so garbage is refused without waiting.
            let n = avail.len().min(8);
            if avail[..n] != MAGIC[..n] {
                return Err(self.poison_magic());
            }
            return Ok(None);
        }
        if avail[..8] != MAGIC {
            return Err(self.poison_magic());
        }
        let len = u32::from_be_bytes([avail[8], avail[9], avail[10], avail[11]]) as usize;
        if len == 0 {
            return Err(self.poison(FrameError::ZeroLength));
        }
        if len > self.max_frame_len {
            return Err(self.poison(FrameError::TooLarge {
                len,
                max: self.max_frame_len,
            }));
        }
        if avail.len() < TCP_PREFIX_LEN + len {
            return Ok(None);
        }
        let body = &avail[TCP_PREFIX_LEN..TCP_PREFIX_LEN + len];
        let result = decode_frame_bytes(body);
        self.start += TCP_PREFIX_LEN + len;
        result.map(Some)
    }

    fn poison_magic(&mut self) -> FrameError {
        let avail = &self.buf[self.start..];
        let mut found = [0u8; 8];
        let n = avail.len().min(8);
        found[..n].copy_from_slice(&avail[..n]);
        self.poison(FrameError::BadMagic { found })
    }

    fn poison(&mut self, e: FrameError) -> FrameError {
        self.buf = Vec::new();
        self.start = 0;
        self.poisoned = Some(e.clone());
        e
    }
}
