//! MAVLink 2 signing (<https://mavlink.io/en/guide/message_signing.html>): keys from files,
//! the options of a link (key, link id, whether unsigned frames are refused) and its state
//! ([`Signing`]: the timestamps it signs with and the last timestamp of each incoming stream,
//! which rejects replays), and the policy each received frame goes through.
//!
//! A signature covers the frame, the link id and a 48-bit timestamp (10 us since
//! 2015-01-01); rust-mavlink verifies it and refuses a stream's timestamp that does not grow,
//! and a new stream more than a minute older than the newest timestamp seen or the clock.

use std::fmt;
use std::path::Path;

use mavlink::{MAVLinkV2MessageRaw, SigningConfig, SigningData};

use super::LinkError;
use crate::mavlink::types::DropReason;

/// Read a MAVLink 2 signing key: a file of exactly 32 bytes (raw key) or 64 hexadecimal
/// characters (surrounding whitespace ignored).
pub fn load_key(path: &Path) -> Result<[u8; 32], LinkError> {
    let key_err = |reason: String| LinkError::Key {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| key_err(e.to_string()))?;
    if let Ok(raw) = <[u8; 32]>::try_from(bytes.as_slice()) {
        return Ok(raw);
    }
    let text = std::str::from_utf8(&bytes).map(str::trim).unwrap_or("");
    parse_hex_key(text).ok_or_else(|| {
        key_err(format!(
            "expected 32 raw bytes or 64 hexadecimal characters, found {} bytes",
            bytes.len()
        ))
    })
}

/// 64 hexadecimal characters to a 32-byte key.
pub fn parse_hex_key(text: &str) -> Option<[u8; 32]> {
    let text = text.as_bytes();
    if text.len() != 64 {
        return None;
    }
    let nibble = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
    let mut key = [0u8; 32];
    for (k, pair) in key.iter_mut().zip(text.chunks_exact(2)) {
        *k = (nibble(pair[0])? << 4) | nibble(pair[1])?;
    }
    Some(key)
}

/// MAVLink 2 signing settings of a link.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningOptions {
    /// Secret key shared by every peer of the link.
    pub key: [u8; 32],
    /// Link id written into the signatures we send.
    pub link_id: u8,
    /// Drop unsigned frames (MAVLink 1 included) instead of accepting them.
    pub require_signed: bool,
}

impl fmt::Debug for SigningOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SigningOptions")
            .field("key", &"<redacted>")
            .field("link_id", &self.link_id)
            .field("require_signed", &self.require_signed)
            .finish()
    }
}

/// Signing state of a link: the key, our link id, replay timestamps per stream.
pub struct Signing {
    data: SigningData,
    require_signed: bool,
}

impl Signing {
    /// Signing state from its options.
    pub fn new(options: &SigningOptions) -> Self {
        Self {
            data: SigningData::from_config(SigningConfig::new(
                options.key,
                options.link_id,
                true,
                !options.require_signed,
            )),
            require_signed: options.require_signed,
        }
    }

    /// The signature policy of one CRC-valid frame (`raw`, at most
    /// [`MAX_FRAME_SIZE`](mavlink::consts::MAX_FRAME_SIZE) bytes) whose header says it is
    /// signed (`signed_flag`, MAVLink 2 only): `Ok(true)` if the signature verifies (a replay
    /// does not), `Ok(false)` for an unsigned frame while unsigned frames are accepted, else
    /// [`DropReason::Unsigned`].
    pub(super) fn check(&self, raw: &[u8], signed_flag: bool) -> Result<bool, DropReason> {
        if !signed_flag {
            return if self.require_signed {
                Err(DropReason::Unsigned)
            } else {
                Ok(false)
            };
        }
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        buf[..raw.len()].copy_from_slice(raw);
        if self
            .data
            .verify_signature(&MAVLinkV2MessageRaw::from_bytes_unparsed(buf))
        {
            Ok(true)
        } else {
            Err(DropReason::Unsigned)
        }
    }

    /// The rust-mavlink signing state, for writing signed frames.
    pub(super) fn data(&self) -> &SigningData {
        &self.data
    }
}

impl fmt::Debug for Signing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Signing")
            .field("require_signed", &self.require_signed)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::link::framing::{deframe, to_frame, IFLAG_SIGNED, SIGNATURE};
    use crate::mavlink::link::testing::{rssi, HDR};
    use crate::mavlink::link::Received;

    #[test]
    fn hex_keys() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let key = parse_hex_key(hex).unwrap();
        assert_eq!(key[0..4], [0x00, 0x11, 0x22, 0x33]);
        assert_eq!(key[31], 0xff);
        assert!(parse_hex_key(&hex[..62]).is_none());
        assert!(parse_hex_key(&hex.replace('a', "g")).is_none());
    }

    #[test]
    fn signing_policy() {
        let opts = SigningOptions {
            key: [7; 32],
            link_id: 3,
            require_signed: true,
        };
        let tx = Signing::new(&opts);
        let signed = to_frame(HDR, &rssi(), Some(&tx));
        assert_eq!(signed[2] & IFLAG_SIGNED, IFLAG_SIGNED);
        let unsigned = to_frame(HDR, &rssi(), None);
        assert_eq!(signed.len(), unsigned.len() + SIGNATURE);

        let strict = Signing::new(&SigningOptions {
            link_id: 0,
            ..opts.clone()
        });
        let got = deframe(&[unsigned.clone(), signed.clone()].concat(), Some(&strict));
        assert_eq!(got[0], Received::Dropped(DropReason::Unsigned));
        match &got[1] {
            Received::Frame(f) => assert!(f.signed),
            other => panic!("{other:?}"),
        }
        // Replay of the same signed frame.
        assert_eq!(
            deframe(&signed, Some(&strict)),
            vec![Received::Dropped(DropReason::Unsigned)]
        );
        // Lax: unsigned accepted, a bad signature still rejected.
        let lax = Signing::new(&SigningOptions {
            key: [8; 32],
            require_signed: false,
            ..opts
        });
        let got = deframe(&[unsigned, signed.clone()].concat(), Some(&lax));
        assert!(matches!(&got[0], Received::Frame(f) if !f.signed));
        assert_eq!(got[1], Received::Dropped(DropReason::Unsigned));
        // No signing: signed frames parse, unverified.
        assert!(matches!(&deframe(&signed, None)[0], Received::Frame(f) if !f.signed));
    }
}
