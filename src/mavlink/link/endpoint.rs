//! Where a link connects: [`Endpoint`] parsed from `udpin:HOST:PORT`, `udpout:HOST:PORT`,
//! `tcpout:HOST:PORT` or `serial:PATH:BAUD`, printed back in the same form, and read and
//! written by serde as that string.

use std::fmt;
use std::net::{IpAddr, SocketAddr, ToSocketAddrs};
use std::str::FromStr;

/// Where a link connects: parsed from `udpin:HOST:PORT`, `udpout:HOST:PORT`,
/// `tcpout:HOST:PORT` or `serial:PATH:BAUD` (the `Display` form parses back).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Bind this address and answer the first accepted peer (until the link times out).
    UdpIn(SocketAddr),
    /// Send to this address from an ephemeral port; replies arrive on that port.
    UdpOut(SocketAddr),
    /// Connect a TCP stream to this address.
    TcpOut(SocketAddr),
    /// A serial device at `baud` bits per second (8N1, no flow control).
    Serial {
        /// Device path, e.g. `/dev/ttyACM0`.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

/// An endpoint string that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid MAVLink endpoint `{input}`: {reason}")]
pub struct EndpointError {
    /// The string given.
    pub input: String,
    /// What is wrong with it.
    pub reason: String,
}

const ENDPOINT_FORMS: &str =
    "expected udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT or serial:PATH:BAUD";

impl FromStr for Endpoint {
    type Err = EndpointError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| EndpointError {
            input: s.to_string(),
            reason,
        };
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| err(ENDPOINT_FORMS.into()))?;
        match scheme {
            "udpin" => resolve(rest).map(Endpoint::UdpIn).map_err(err),
            "udpout" => resolve(rest).map(Endpoint::UdpOut).map_err(err),
            "tcpout" => resolve(rest).map(Endpoint::TcpOut).map_err(err),
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(|| {
                    err("serial needs PATH:BAUD, e.g. serial:/dev/ttyACM0:57600".into())
                })?;
                if path.is_empty() {
                    return Err(err("empty serial device path".into()));
                }
                let baud =
                    baud.parse::<u32>().ok().filter(|&b| b > 0).ok_or_else(|| {
                        err(format!("baud rate `{baud}` is not a positive integer"))
                    })?;
                Ok(Endpoint::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            other => Err(err(format!("unknown scheme `{other}`; {ENDPOINT_FORMS}"))),
        }
    }
}

/// `HOST:PORT` (IPv6 in brackets) to a socket address; host names resolve, IPv4 first.
fn resolve(host_port: &str) -> Result<SocketAddr, String> {
    let (host, port) = host_port
        .rsplit_once(':')
        .ok_or_else(|| format!("`{host_port}` has no port; expected HOST:PORT"))?;
    let port: u16 = port
        .parse()
        .map_err(|_| format!("port `{port}` is not a number in 0..=65535"))?;
    let host = host
        .strip_prefix('[')
        .and_then(|h| h.strip_suffix(']'))
        .unwrap_or(host);
    if host.is_empty() {
        return Err("empty host".into());
    }
    if let Ok(ip) = host.parse::<IpAddr>() {
        return Ok(SocketAddr::new(ip, port));
    }
    let addrs: Vec<SocketAddr> = (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve host `{host}`: {e}"))?
        .collect();
    addrs
        .iter()
        .find(|a| a.is_ipv4())
        .or_else(|| addrs.first())
        .copied()
        .ok_or_else(|| format!("host `{host}` resolves to no address"))
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Endpoint::UdpIn(a) => write!(f, "udpin:{a}"),
            Endpoint::UdpOut(a) => write!(f, "udpout:{a}"),
            Endpoint::TcpOut(a) => write!(f, "tcpout:{a}"),
            Endpoint::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

impl serde::Serialize for Endpoint {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Endpoint {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_parse_and_print() {
        for s in [
            "udpin:0.0.0.0:14550",
            "udpout:127.0.0.1:14551",
            "tcpout:127.0.0.1:5760",
            "udpin:[::1]:14550",
            "serial:/dev/ttyACM0:921600",
        ] {
            let e: Endpoint = s.parse().unwrap();
            assert_eq!(e.to_string(), s);
        }
        assert_eq!(
            "udpout:localhost:14550".parse::<Endpoint>().unwrap(),
            Endpoint::UdpOut("127.0.0.1:14550".parse().unwrap())
        );
        assert_eq!(
            "serial:COM3:57600".parse::<Endpoint>().unwrap(),
            Endpoint::Serial {
                path: "COM3".into(),
                baud: 57600
            }
        );
        for (bad, needle) in [
            ("14550", "expected udpin"),
            ("udp:1.2.3.4:5", "unknown scheme `udp`"),
            ("udpin:1.2.3.4", "no port"),
            ("udpin:1.2.3.4:99999", "port `99999`"),
            ("udpin::14550", "empty host"),
            ("serial:/dev/ttyUSB0", "PATH:BAUD"),
            ("serial:/dev/ttyUSB0:fast", "baud rate `fast`"),
            ("serial::57600", "empty serial device path"),
        ] {
            let e = bad.parse::<Endpoint>().unwrap_err();
            assert!(e.to_string().contains(needle), "{bad}: {e}");
            assert!(e.to_string().contains(bad), "{bad}: {e}");
        }
    }
}
