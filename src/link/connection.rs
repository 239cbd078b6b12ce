//! Opening a MAVLink link and moving frames over it: the address forms of the `mavlink` crate,
//! our own system/component ids, MAVLink 2 out, any version in, and MAVLink 2 signing with a
//! count of the frames signing refused.
//!
//! Why a wrapper and not the crate's connection alone: with signing configured, the crate drops
//! unsigned and badly signed frames silently (`recv` just keeps waiting), so a wrong key looks
//! exactly like a dead link. [`Link`] therefore opens the crate's connection *without* signing,
//! receives raw frames (CRC already checked by the crate), verifies their signature itself with
//! the crate's own [`SigningData::verify_signature`] (timestamps and replay included), counts what
//! it refuses, and signs what it sends with [`SigningData::sign_message`]. The driver compares
//! frames refused against frames accepted to tell "traffic refused by signing" from "no traffic".

use std::fmt;
use std::io;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{
    AsyncConnectable, AsyncConnection, AsyncMavConnection, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader,
    MavlinkVersion, Message, SerialConfig, SigningConfig, SigningData, TcpConfig, TcpMode, UdpConfig, UdpMode,
};

/// Default own system id: 255, what ground stations use (MAVProxy, QGroundControl).
pub const DEFAULT_SYSTEM_ID: u8 = 255;
/// Default own component id: 191, MAV_COMP_ID_ONBOARD_COMPUTER's neighbour used by companion
/// tools (MAVProxy's default component is 230; 191 keeps us apart from it).
pub const DEFAULT_COMPONENT_ID: u8 = 191;
/// Receive buffer asked for on UDP links (bytes; the kernel caps it at `net.core.rmem_max`).
/// The default (about 200 kB, some 250 small datagrams on Linux) overflows when the calibrator
/// is descheduled for a few tens of milliseconds while a vehicle streams thousands of messages a
/// second (SITL at a speed-up, a burst after a radio stall); every datagram lost there is an IMU
/// sample or fix the estimator never sees.
pub const UDP_RECV_BUFFER_BYTES: usize = 4 << 20;

/// Length of a MAVLink 2 signing key (mavlink.io "Message Signing": a 32-byte secret key).
pub const SIGNING_KEY_BYTES: usize = 32;

/// What can go wrong opening or using a link.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address is not one of the accepted forms.
    #[error(
        "bad link address `{address}`: {why}; use udpin:IP:PORT, udpout:HOST:PORT, tcpin:IP:PORT, tcpout:HOST:PORT or serial:DEVICE:BAUD"
    )]
    BadAddress {
        /// The address as given.
        address: String,
        /// What is wrong with it.
        why: String,
    },
    /// The transport could not be opened (port in use, no such device, connection refused).
    #[error("cannot open link {address}: {source}")]
    Open {
        /// The address as given.
        address: String,
        /// The operating system's error.
        source: io::Error,
    },
    /// The signing key file could not be read or is not a 32-byte key.
    #[error("signing key {}: {why}", path.display())]
    SigningKey {
        /// The key file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// The other end closed a stream transport (TCP) or the serial device went away.
    #[error("link closed: {0}")]
    Closed(String),
    /// A frame could not be written (the datagram/stream write failed).
    #[error("send failed: {0}")]
    Send(String),
}

/// A link address in the `mavlink` crate's forms.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Address {
    /// `udpin:IP:PORT`: listen; replies go to the last sender (nothing is sent before a frame
    /// arrives).
    UdpIn(String),
    /// `udpout:HOST:PORT`: send to HOST:PORT, receive from anyone.
    UdpOut(String),
    /// `tcpin:IP:PORT`: accept one TCP client.
    TcpIn(String),
    /// `tcpout:HOST:PORT`: connect to a TCP server (ArduPilot SITL's 5760).
    TcpOut(String),
    /// `serial:DEVICE:BAUD`; DEVICE may itself contain ':' (`/dev/serial/by-path/…`).
    Serial {
        /// The device path.
        device: String,
        /// Baud rate, bit/s.
        baud: u32,
    },
}

impl FromStr for Address {
    type Err = LinkError;

    fn from_str(address: &str) -> Result<Self, LinkError> {
        let bad = |why: &str| LinkError::BadAddress {
            address: address.to_string(),
            why: why.to_string(),
        };
        let (scheme, rest) = address.split_once(':').ok_or_else(|| bad("no `scheme:` prefix"))?;
        let host_port = |rest: &str| -> Result<String, LinkError> {
            // The port is after the last colon (an IPv6 host has colons of its own).
            let (host, port) = rest.rsplit_once(':').ok_or_else(|| bad("no `:PORT`"))?;
            if host.is_empty() {
                return Err(bad("empty host"));
            }
            port.parse::<u16>()
                .map_err(|_| bad("the port is not a number from 0 to 65535"))?;
            Ok(rest.to_string())
        };
        match scheme {
            "udpin" => Ok(Self::UdpIn(host_port(rest)?)),
            "udpout" => Ok(Self::UdpOut(host_port(rest)?)),
            "tcpin" => Ok(Self::TcpIn(host_port(rest)?)),
            "tcpout" => Ok(Self::TcpOut(host_port(rest)?)),
            "serial" => {
                // The crate's own parser splits at the first colon, which breaks device names
                // such as /dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0; the baud rate is
                // always after the last one.
                let (device, baud) = rest.rsplit_once(':').ok_or_else(|| bad("no `:BAUD`"))?;
                if device.is_empty() {
                    return Err(bad("empty device name"));
                }
                let baud = baud
                    .parse::<u32>()
                    .ok()
                    .filter(|b| *b > 0)
                    .ok_or_else(|| bad("the baud rate is not a positive integer"))?;
                Ok(Self::Serial {
                    device: device.to_string(),
                    baud,
                })
            }
            other => Err(bad(&format!("unknown scheme `{other}`"))),
        }
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
            Self::TcpIn(a) => write!(f, "tcpin:{a}"),
            Self::TcpOut(a) => write!(f, "tcpout:{a}"),
            Self::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

/// A MAVLink 2 signing secret.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey(pub [u8; SIGNING_KEY_BYTES]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never print a secret.
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// Reads a key file: 64 hexadecimal digits (surrounding whitespace allowed, as `xxd -p`
    /// or MAVProxy's `signing key` hex form), or exactly 32 raw bytes.
    pub fn from_file(path: &Path) -> Result<Self, LinkError> {
        let bad = |why: String| LinkError::SigningKey {
            path: path.to_path_buf(),
            why,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        Self::from_bytes(&bytes).map_err(bad)
    }

    /// Parses key file contents (see [`SigningKey::from_file`]).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let text: String = std::str::from_utf8(bytes)
            .map(|s| s.chars().filter(|c| !c.is_whitespace()).collect())
            .unwrap_or_default();
        if text.len() == 2 * SIGNING_KEY_BYTES && text.chars().all(|c| c.is_ascii_hexdigit()) {
            let mut key = [0u8; SIGNING_KEY_BYTES];
            for (i, byte) in key.iter_mut().enumerate() {
                *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).expect("checked hex digits");
            }
            return Ok(Self(key));
        }
        if bytes.len() == SIGNING_KEY_BYTES {
            let mut key = [0u8; SIGNING_KEY_BYTES];
            key.copy_from_slice(bytes);
            return Ok(Self(key));
        }
        Err(format!(
            "expected 64 hex digits or {SIGNING_KEY_BYTES} raw bytes, found {} bytes",
            bytes.len()
        ))
    }
}

/// How incoming and outgoing frames are signed.
#[derive(Debug, Clone)]
pub struct Signing {
    /// The shared secret.
    pub key: SigningKey,
    /// Our link id in outgoing signatures.
    pub link_id: u8,
    /// Accept unsigned (and MAVLink 1) frames too; badly signed ones are refused regardless.
    pub allow_unsigned: bool,
}

/// Our identity on the link and the signing set-up.
#[derive(Debug, Clone)]
pub struct LinkOptions {
    /// Our system id (≤ 255: the crate sets a non-standard flag above that).
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    /// MAVLink 2 signing, if any.
    pub signing: Option<Signing>,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            system_id: DEFAULT_SYSTEM_ID,
            component_id: DEFAULT_COMPONENT_ID,
            signing: None,
        }
    }
}

/// An open error named by the address the user gave rather than the socket's local one.
fn with_address(e: LinkError, address: &Address) -> LinkError {
    match e {
        LinkError::Open { source, .. } => LinkError::Open {
            address: address.to_string(),
            source,
        },
        other => other,
    }
}

/// Frame counts of a link since it was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkCounts {
    /// Frames handed to the caller.
    pub frames_accepted: u64,
    /// Frames with a valid CRC refused because they were unsigned (or MAVLink 1) while signing
    /// is required.
    pub frames_refused_unsigned: u64,
    /// Frames with a valid CRC whose signature did not verify (wrong key, replayed or stale
    /// timestamp).
    pub frames_refused_bad_signature: u64,
    /// Frames with a valid CRC whose payload the dialect could not decode.
    pub frames_undecodable: u64,
    /// Frames sent.
    pub frames_sent: u64,
    /// Frames lost on the way in: gaps in each sender's sequence numbers (a lossy radio, a full
    /// socket buffer). Counted for up to [`MAX_SEQUENCE_SENDERS`] senders.
    pub frames_lost: u64,
}

/// Senders (system, component) whose sequence numbers are followed for [`LinkCounts::frames_lost`].
pub const MAX_SEQUENCE_SENDERS: usize = 64;

/// The frames missing between a sender's last sequence number and this one: MAVLink's sequence is
/// a u8 that each sender increments per frame, so a jump of k > 1 means k − 1 frames lost (a
/// repeat, k = 0, loses none).
fn sequence_gap(last: u8, now: u8) -> u64 {
    u64::from(now.wrapping_sub(last).saturating_sub(1))
}

impl LinkCounts {
    /// Frames refused by signing, for whatever reason.
    pub fn frames_refused(&self) -> u64 {
        self.frames_refused_unsigned + self.frames_refused_bad_signature
    }
}

/// One open MAVLink link: receive (cancel-safe) and send (never race it), with our ids, MAVLink 2
/// out, MAVLink 1 or 2 in, and signing checked here (see the module doc).
pub struct Link {
    connection: AsyncConnection<MavMessage>,
    signing: Option<SigningData>,
    allow_unsigned: bool,
    system_id: u8,
    component_id: u8,
    sequence: AtomicU8,
    accepted: AtomicU64,
    refused_unsigned: AtomicU64,
    refused_bad_signature: AtomicU64,
    undecodable: AtomicU64,
    sent: AtomicU64,
    lost: AtomicU64,
    last_sequence: std::sync::Mutex<std::collections::BTreeMap<(u8, u8), u8>>,
}

impl fmt::Debug for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Link")
            .field("system_id", &self.system_id)
            .field("component_id", &self.component_id)
            .field("signing", &self.signing.is_some())
            .field("counts", &self.counts())
            .finish()
    }
}

impl Link {
    /// Opens `address`. `tcpin` waits for a client: wrap the call in a timeout.
    pub async fn open(address: &Address, options: LinkOptions) -> Result<Self, LinkError> {
        let open_err = |source: io::Error| LinkError::Open {
            address: address.to_string(),
            source,
        };
        let connection = match address {
            // UDP sockets are made here (not by the crate) so their receive buffer can be set.
            Address::UdpIn(a) => {
                let socket = std::net::UdpSocket::bind(a.as_str()).map_err(open_err)?;
                return Self::from_udp_socket(socket, UdpMode::Udpin, options)
                    .await
                    .map_err(|e| with_address(e, address));
            }
            Address::UdpOut(a) => {
                let peer = std::net::ToSocketAddrs::to_socket_addrs(a.as_str())
                    .map_err(open_err)?
                    .next()
                    .ok_or_else(|| open_err(io::Error::new(io::ErrorKind::NotFound, "no address for this host")))?;
                let local = if peer.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" };
                let socket = std::net::UdpSocket::bind(local).map_err(open_err)?;
                socket.connect(peer).map_err(open_err)?;
                return Self::from_udp_socket(socket, UdpMode::Udpout, options)
                    .await
                    .map_err(|e| with_address(e, address));
            }
            Address::TcpIn(a) => {
                TcpConfig::new(a.clone(), TcpMode::TcpIn)
                    .connect_async::<MavMessage>()
                    .await
            }
            Address::TcpOut(a) => {
                TcpConfig::new(a.clone(), TcpMode::TcpOut)
                    .connect_async::<MavMessage>()
                    .await
            }
            Address::Serial { device, baud } => {
                SerialConfig::new(device.clone(), *baud)
                    .connect_async::<MavMessage>()
                    .await
            }
        }
        .map_err(open_err)?;
        Ok(Self::from_connection(connection, options))
    }

    /// Listens on an already bound UDP socket (`udpin`), so a test can bind port 0 and learn the
    /// port before the other end starts.
    pub async fn udp_in_from_socket(socket: std::net::UdpSocket, options: LinkOptions) -> Result<Self, LinkError> {
        Self::from_udp_socket(socket, UdpMode::Udpin, options).await
    }

    /// Sends to the peer an already bound and connected UDP socket names (`udpout`).
    pub async fn udp_out_from_socket(socket: std::net::UdpSocket, options: LinkOptions) -> Result<Self, LinkError> {
        Self::from_udp_socket(socket, UdpMode::Udpout, options).await
    }

    async fn from_udp_socket(
        socket: std::net::UdpSocket,
        mode: UdpMode,
        options: LinkOptions,
    ) -> Result<Self, LinkError> {
        let address = socket.local_addr().map(|a| a.to_string()).unwrap_or_default();
        let open_err = |source: io::Error| LinkError::Open {
            address: address.clone(),
            source,
        };
        if let Err(e) = socket2::SockRef::from(&socket).set_recv_buffer_size(UDP_RECV_BUFFER_BYTES) {
            tracing::debug!(error = %e, "UDP receive buffer left at the system default");
        }
        let config = UdpConfig::from_socket(socket, mode).map_err(open_err)?;
        let connection = config.connect_async::<MavMessage>().await.map_err(open_err)?;
        Ok(Self::from_connection(connection, options))
    }

    /// Wraps a connection the crate opened (without signing: see the module doc).
    pub fn from_connection(mut connection: AsyncConnection<MavMessage>, options: LinkOptions) -> Self {
        // pymavlink and older ground stations send MAVLink 1 unless told otherwise.
        connection.set_allow_recv_any_version(true);
        connection.set_protocol_version(MavlinkVersion::V2);
        let allow_unsigned = options.signing.as_ref().is_none_or(|s| s.allow_unsigned);
        let signing = options.signing.map(|s| {
            // sign_outgoing = true; allow_unsigned is applied here, not by the crate.
            SigningData::from_config(SigningConfig::new(s.key.0, s.link_id, true, s.allow_unsigned))
        });
        Self {
            connection,
            signing,
            allow_unsigned,
            system_id: options.system_id,
            component_id: options.component_id,
            sequence: AtomicU8::new(0),
            accepted: AtomicU64::new(0),
            refused_unsigned: AtomicU64::new(0),
            refused_bad_signature: AtomicU64::new(0),
            undecodable: AtomicU64::new(0),
            sent: AtomicU64::new(0),
            lost: AtomicU64::new(0),
            last_sequence: std::sync::Mutex::new(std::collections::BTreeMap::new()),
        }
    }

    /// Our system id.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// Our component id.
    pub fn component_id(&self) -> u8 {
        self.component_id
    }

    /// Frame counts so far.
    pub fn counts(&self) -> LinkCounts {
        LinkCounts {
            frames_accepted: self.accepted.load(Ordering::Relaxed),
            frames_refused_unsigned: self.refused_unsigned.load(Ordering::Relaxed),
            frames_refused_bad_signature: self.refused_bad_signature.load(Ordering::Relaxed),
            frames_undecodable: self.undecodable.load(Ordering::Relaxed),
            frames_sent: self.sent.load(Ordering::Relaxed),
            frames_lost: self.lost.load(Ordering::Relaxed),
        }
    }

    /// The next frame that passes CRC and signing and decodes. Cancel-safe: the only await is the
    /// crate's `recv_raw`, which keeps partial frames buffered; everything after it is synchronous.
    /// UDP never ends with an error (the crate retries); TCP/serial end with [`LinkError::Closed`].
    pub async fn recv(&self) -> Result<(MavHeader, MavMessage), LinkError> {
        loop {
            let raw = self
                .connection
                .recv_raw()
                .await
                .map_err(|e| LinkError::Closed(e.to_string()))?;
            if !self.signature_ok(&raw) {
                continue;
            }
            let header = MavHeader {
                system_id: raw.system_id(),
                component_id: raw.component_id(),
                sequence: raw.sequence(),
            };
            self.follow_sequence(&header);
            match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                Ok(msg) => {
                    self.accepted.fetch_add(1, Ordering::Relaxed);
                    return Ok((header, msg));
                }
                Err(_) => {
                    self.undecodable.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    /// Counts the frames lost since this sender's previous frame (see [`LinkCounts::frames_lost`]).
    fn follow_sequence(&self, header: &MavHeader) {
        let sender = (header.system_id as u8, header.component_id);
        let mut last = self.last_sequence.lock().unwrap_or_else(|e| e.into_inner());
        let gap = match last.get(&sender) {
            Some(&prev) => sequence_gap(prev, header.sequence),
            None if last.len() >= MAX_SEQUENCE_SENDERS => return,
            None => 0,
        };
        last.insert(sender, header.sequence);
        if gap > 0 {
            self.lost.fetch_add(gap, Ordering::Relaxed);
        }
    }

    fn signature_ok(&self, raw: &MAVLinkMessageRaw) -> bool {
        let Some(signing) = &self.signing else {
            return true;
        };
        let signed = matches!(raw, MAVLinkMessageRaw::V2(v2) if v2.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED != 0);
        match raw {
            MAVLinkMessageRaw::V2(v2) if signed => {
                if signing.verify_signature(v2) {
                    true
                } else {
                    self.refused_bad_signature.fetch_add(1, Ordering::Relaxed);
                    false
                }
            }
            _ if self.allow_unsigned => true,
            _ => {
                self.refused_unsigned.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Sends one message as MAVLink 2 from our ids, signed when a key is set. Not cancel-safe
    /// (the crate writes with `write_all`): never race it inside `select!`.
    pub async fn send(&self, msg: &MavMessage) -> Result<(), LinkError> {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(signing) => {
                raw.serialize_message_for_signing(header, msg);
                signing.sign_message(&mut raw);
            }
            None => raw.serialize_message(header, msg),
        }
        self.connection
            .send_raw(&MAVLinkMessageRaw::V2(raw))
            .await
            .map_err(|e| LinkError::Send(e.to_string()))?;
        self.sent.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_count_the_frames_lost_across_the_wrap() {
        assert_eq!(sequence_gap(7, 8), 0);
        assert_eq!(sequence_gap(7, 7), 0, "a repeat loses nothing");
        assert_eq!(sequence_gap(7, 10), 2);
        assert_eq!(sequence_gap(254, 1), 2, "254 → 1 misses 255 and 0");
        assert_eq!(sequence_gap(255, 0), 0);
    }

    #[test]
    fn serial_device_with_colons_splits_at_the_last_colon() {
        let a: Address = "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0:57600"
            .parse()
            .unwrap();
        assert_eq!(
            a,
            Address::Serial {
                device: "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0".into(),
                baud: 57600
            }
        );
        assert_eq!(
            a.to_string(),
            "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0:57600"
        );
    }

    #[test]
    fn address_forms() {
        assert_eq!(
            "udpin:0.0.0.0:14550".parse::<Address>().unwrap(),
            Address::UdpIn("0.0.0.0:14550".into())
        );
        assert_eq!(
            "udpout:localhost:14550".parse::<Address>().unwrap(),
            Address::UdpOut("localhost:14550".into())
        );
        assert_eq!(
            "tcpout:127.0.0.1:5760".parse::<Address>().unwrap(),
            Address::TcpOut("127.0.0.1:5760".into())
        );
        assert_eq!(
            "tcpin:0.0.0.0:5760".parse::<Address>().unwrap(),
            Address::TcpIn("0.0.0.0:5760".into())
        );
        for bad in [
            "udp:1.2.3.4:5",
            "udpin:1.2.3.4",
            "udpin:1.2.3.4:99999",
            "serial:/dev/ttyUSB0",
            "serial::57600",
            "serial:/dev/ttyUSB0:0",
            "udpin::14550",
            "14550",
        ] {
            assert!(
                matches!(bad.parse::<Address>(), Err(LinkError::BadAddress { .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn signing_key_hex_or_raw() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = SigningKey::from_bytes(hex.as_bytes()).unwrap();
        assert_eq!(k.0[1], 0x11);
        assert_eq!(k.0[31], 0xff);
        let raw: Vec<u8> = (0u8..32).collect();
        assert_eq!(SigningKey::from_bytes(&raw).unwrap().0[5], 5);
        assert!(SigningKey::from_bytes(b"abc").is_err());
        assert!(SigningKey::from_bytes(&[0u8; 33]).is_err());
        assert_eq!(format!("{k:?}"), "SigningKey(..)");
    }
}
