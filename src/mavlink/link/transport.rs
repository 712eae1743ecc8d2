//! The sockets of a link: a `udpin` socket bound to its address, a `udpout` socket bound to an
//! ephemeral port beside its target, a TCP stream (`tcpout`) or a serial port, and any other
//! byte stream. Bytes in and out only: framing, signing and trust are the link's.

use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpStream, UdpSocket};

use super::endpoint::Endpoint;
use super::LinkError;

/// A byte stream a link can run over.
pub(super) trait StreamIo: AsyncRead + AsyncWrite + Send + Unpin {}
impl<T: AsyncRead + AsyncWrite + Send + Unpin> StreamIo for T {}

/// The socket of one link.
pub(super) enum Transport {
    /// The peer is the link's [`Admission`](super::trust::Admission) peer lock.
    UdpIn { socket: UdpSocket },
    UdpOut {
        socket: UdpSocket,
        target: SocketAddr,
    },
    Stream {
        io: Box<dyn StreamIo>,
        peer: Option<SocketAddr>,
        local: Option<SocketAddr>,
    },
}

/// What one read from a [`Transport`] gave.
pub(super) enum Incoming {
    /// A datagram of `len` bytes from `from`.
    Datagram { len: usize, from: SocketAddr },
    /// `len` more bytes of the stream.
    Stream { len: usize },
    /// Nothing: an ICMP-induced error that only concerns an earlier send.
    Nothing,
}

impl Transport {
    /// Bind or connect `endpoint` (see [`Link::open`](super::Link::open)).
    pub(super) async fn open(endpoint: &Endpoint) -> io::Result<Self> {
        Ok(match endpoint {
            Endpoint::UdpIn(addr) => Transport::UdpIn {
                socket: UdpSocket::bind(addr).await?,
            },
            Endpoint::UdpOut(target) => Transport::UdpOut {
                socket: UdpSocket::bind(udpout_bind_addr(target)).await?,
                target: *target,
            },
            Endpoint::TcpOut(addr) => {
                let stream = TcpStream::connect(addr).await?;
                stream.set_nodelay(true)?;
                Transport::Stream {
                    peer: stream.peer_addr().ok(),
                    local: stream.local_addr().ok(),
                    io: Box::new(stream),
                }
            }
            Endpoint::Serial { path, baud } => {
                use tokio_serial::SerialPortBuilderExt;
                let port = tokio_serial::new(path.as_str(), *baud).open_native_async()?;
                Self::stream(port)
            }
        })
    }

    /// Any byte stream, without addresses.
    pub(super) fn stream(io: impl AsyncRead + AsyncWrite + Send + Unpin + 'static) -> Self {
        Transport::Stream {
            io: Box::new(io),
            peer: None,
            local: None,
        }
    }

    /// The local socket address, if any.
    pub(super) fn local_addr(&self) -> Option<SocketAddr> {
        match self {
            Transport::UdpIn { socket, .. } | Transport::UdpOut { socket, .. } => {
                socket.local_addr().ok()
            }
            Transport::Stream { local, .. } => *local,
        }
    }

    /// A `udpin` socket (it answers the peer its link locked).
    pub(super) fn is_udpin(&self) -> bool {
        matches!(self, Transport::UdpIn { .. })
    }

    /// The `udpout` target (the only address it hears).
    pub(super) fn target(&self) -> Option<SocketAddr> {
        match self {
            Transport::UdpOut { target, .. } => Some(*target),
            _ => None,
        }
    }

    /// The address of a stream's peer, if it has one.
    pub(super) fn stream_peer(&self) -> Option<SocketAddr> {
        match self {
            Transport::Stream { peer, .. } => *peer,
            _ => None,
        }
    }

    /// Read one datagram or what the stream has into `buf`; `label` names the link in errors.
    pub(super) async fn read(
        &mut self,
        buf: &mut [u8],
        label: &str,
    ) -> Result<Incoming, LinkError> {
        match self {
            Transport::UdpIn { socket } | Transport::UdpOut { socket, .. } => {
                Ok(match recv_datagram(socket, buf, label).await? {
                    Some((len, from)) => Incoming::Datagram { len, from },
                    None => Incoming::Nothing,
                })
            }
            Transport::Stream { io, .. } => match io.read(buf).await {
                Ok(0) => Err(LinkError::Closed(label.to_string())),
                Ok(len) => Ok(Incoming::Stream { len }),
                Err(e) if is_closed(&e) => Err(LinkError::Closed(label.to_string())),
                Err(source) => Err(LinkError::Io {
                    link: label.to_string(),
                    source,
                }),
            },
        }
    }

    /// Write `bytes`: to `udpin_peer` from a `udpin` socket (nothing without one; `false`), to
    /// the target from `udpout`, into the stream otherwise. `label` names the link in errors.
    pub(super) async fn write(
        &mut self,
        bytes: &[u8],
        udpin_peer: Option<SocketAddr>,
        label: &str,
    ) -> Result<bool, LinkError> {
        let io_err = |source| LinkError::Io {
            link: label.to_string(),
            source,
        };
        match self {
            Transport::UdpIn { socket } => match udpin_peer {
                Some(peer) => {
                    socket.send_to(bytes, peer).await.map_err(io_err)?;
                }
                None => return Ok(false),
            },
            Transport::UdpOut { socket, target } => {
                socket.send_to(bytes, *target).await.map_err(io_err)?;
            }
            Transport::Stream { io, .. } => {
                let written = match io.write_all(bytes).await {
                    Ok(()) => io.flush().await,
                    Err(e) => Err(e),
                };
                match written {
                    Ok(()) => {}
                    Err(e) if is_closed(&e) => return Err(LinkError::Closed(label.to_string())),
                    Err(e) => return Err(io_err(e)),
                }
            }
        }
        Ok(true)
    }
}

/// The local address a `udpout` link binds for `target`: loopback for a loopback target (only
/// local processes can reach the socket), any interface otherwise; an OS-chosen port.
fn udpout_bind_addr(target: &SocketAddr) -> SocketAddr {
    let ip: IpAddr = match (target.ip().is_loopback(), target.is_ipv4()) {
        (true, true) => Ipv4Addr::LOCALHOST.into(),
        (true, false) => Ipv6Addr::LOCALHOST.into(),
        (false, true) => Ipv4Addr::UNSPECIFIED.into(),
        (false, false) => Ipv6Addr::UNSPECIFIED.into(),
    };
    SocketAddr::new(ip, 0)
}

/// A stream error that means the peer went away.
fn is_closed(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::UnexpectedEof
    )
}

/// One datagram; `None` after an ICMP-induced error that only concerns an earlier send.
async fn recv_datagram(
    socket: &UdpSocket,
    buf: &mut [u8],
    label: &str,
) -> Result<Option<(usize, SocketAddr)>, LinkError> {
    match socket.recv_from(buf).await {
        Ok(r) => Ok(Some(r)),
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::ConnectionRefused | io::ErrorKind::ConnectionReset
            ) =>
        {
            Ok(None)
        }
        Err(source) => Err(LinkError::Io {
            link: label.to_string(),
            source,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::link::testing::addr;

    #[test]
    fn udpout_binds_loopback_for_a_loopback_target() {
        assert_eq!(
            udpout_bind_addr(&addr("127.0.0.1:14550")),
            addr("127.0.0.1:0")
        );
        assert_eq!(udpout_bind_addr(&addr("[::1]:14550")), addr("[::1]:0"));
        assert_eq!(
            udpout_bind_addr(&addr("192.168.1.5:14550")),
            addr("0.0.0.0:0")
        );
        assert_eq!(
            udpout_bind_addr(&addr("[2001:db8::1]:14550")),
            addr("[::]:0")
        );
    }
}
