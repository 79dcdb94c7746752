//! The connection side of `stance serve`: an accept loop with a cap on open connections
//! and backoff on accept errors, connections that close their batches when they go
//! (`--close-on-disconnect`), and optional token authentication.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tonic::{Request, Status};

use crate::registry::Registry;
use crate::status::Refusal;

/// What the accept loop enforces.
#[derive(Clone)]
pub struct ConnectionPolicy {
    /// Most connections open at once; beyond it new ones wait in the listen backlog.
    pub max_connections: usize,
    /// Close the batches a connection created when it closes.
    pub close_on_disconnect: bool,
    /// The registry whose batches a closing connection frees.
    pub registry: Arc<Registry>,
}

/// An accepted connection: its slot under the connection cap, and (with
/// `--close-on-disconnect`) its batches, are released when hyper drops it.
pub struct Connection {
    stream: TcpStream,
    info: TcpConnectInfo,
    _release: Release,
}

struct Release {
    _slot: OwnedSemaphorePermit,
    peer: Option<SocketAddr>,
    registry: Option<Arc<Registry>>,
}

impl Drop for Release {
    fn drop(&mut self) {
        if let (Some(registry), Some(peer)) = (&self.registry, self.peer) {
            for id in registry.close_connection(peer) {
                tracing::info!(batch_id = %id, %peer, "batch closed with its connection");
            }
        }
    }
}

impl Connected for Connection {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.info.clone()
    }
}

impl AsyncRead for Connection {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Connection {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Longest pause after repeated accept errors.
const MAX_BACKOFF: Duration = Duration::from_secs(1);

/// Accepted connections, Nagle's algorithm off (a step's small response must not wait for
/// the client's delayed ACK, ~40 ms). At most `max_connections` are open at once. An accept
/// error (EMFILE: out of file handles) pauses the loop, 5 ms doubling up to 1 s, instead of
/// spinning on a listener that stays readable.
pub fn incoming(
    listener: TcpListener,
    policy: ConnectionPolicy,
) -> ReceiverStream<io::Result<Connection>> {
    let (sender, receiver) = mpsc::channel(16);
    let slots = Arc::new(Semaphore::new(policy.max_connections.max(1)));
    tokio::spawn(async move {
        let mut backoff = Duration::from_millis(5);
        loop {
            let Ok(slot) = slots.clone().acquire_owned().await else {
                return;
            };
            let (stream, peer) = match listener.accept().await {
                Ok(accepted) => accepted,
                Err(e) => {
                    tracing::warn!(
                        "accepting a connection failed ({e}); pausing {} ms",
                        backoff.as_millis()
                    );
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(MAX_BACKOFF);
                    continue;
                }
            };
            backoff = Duration::from_millis(5);
            if let Err(e) = stream.set_nodelay(true) {
                tracing::warn!(%peer, "cannot set TCP_NODELAY ({e})");
            }
            let connection = Connection {
                info: TcpConnectInfo {
                    local_addr: stream.local_addr().ok(),
                    remote_addr: Some(peer),
                },
                stream,
                _release: Release {
                    _slot: slot,
                    peer: Some(peer),
                    registry: policy.close_on_disconnect.then(|| policy.registry.clone()),
                },
            };
            if sender.send(Ok(connection)).await.is_err() {
                return; // the server stopped
            }
        }
    });
    ReceiverStream::new(receiver)
}

/// The metadata key clients send their token in: `authorization: Bearer <token>`.
pub const AUTHORIZATION: &str = "authorization";

/// Checks `authorization: Bearer <token>` on every call of a service (constant-time, by
/// comparing BLAKE3 digests); UNAUTHENTICATED otherwise. `None`: no authentication.
#[derive(Clone)]
pub struct TokenCheck {
    expected: Option<blake3::Hash>,
}

impl TokenCheck {
    /// A check for `token` (`None`: every call passes).
    pub fn new(token: Option<&str>) -> Self {
        Self {
            expected: token.map(|t| blake3::hash(t.as_bytes())),
        }
    }

    /// The interceptor: passes a call carrying the token.
    pub fn check(&self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = self.expected else {
            return Ok(request);
        };
        let given = request
            .metadata()
            .get(AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(token) if blake3::hash(token.as_bytes()) == expected => Ok(request),
            Some(_) => Err(Refusal::Unauthenticated(
                "authorization: the token does not match this server's".into(),
            )
            .into()),
            None => Err(Refusal::Unauthenticated(
                "authorization: this server requires `authorization: Bearer <token>` metadata \
                 (the Python client: Client(auth_token=...) or STANCE_AUTH_TOKEN)"
                    .into(),
            )
            .into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked_exactly() {
        let check = TokenCheck::new(Some("s3cret"));
        let with = |value: &str| {
            let mut request = Request::new(());
            request
                .metadata_mut()
                .insert(AUTHORIZATION, value.parse().unwrap());
            request
        };
        assert!(check.check(with("Bearer s3cret")).is_ok());
        for wrong in ["Bearer s3cre", "Bearer s3cret ", "s3cret", "Bearer "] {
            let err = check.check(with(wrong)).unwrap_err();
            assert_eq!(err.code(), tonic::Code::Unauthenticated, "{wrong}");
        }
        assert!(check.check(Request::new(())).is_err());
        assert!(TokenCheck::new(None).check(Request::new(())).is_ok());
    }
}
