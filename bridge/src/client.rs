//! A blocking Rust client: connect to an instance, send a request, wait for its answer.

use std::time::{Duration, Instant};

use iceoryx2::node::{Node, NodeBuilder};

use crate::error::WireError;
use crate::outcome::RankOutcome;
use crate::request::RankRequest;
use crate::response::decode_response;
use crate::transport::{ClientPorts, Ipc, OpenError};
use crate::wire::{RequestHeader, ResponseHeader};

/// How a client connects and waits.
#[derive(Debug, Clone, Copy)]
pub struct ClientOptions {
    /// Longest wait for one answer.
    pub timeout: Duration,
    /// Keep retrying to open the services for this long (the selector may still be starting).
    pub connect_timeout: Duration,
    /// Request slices are preallocated for this many bytes (larger ones grow, at a cost).
    pub max_request_bytes: usize,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(30),
            connect_timeout: Duration::from_secs(5),
            max_request_bytes: 64 << 20,
        }
    }
}

/// What can go wrong between sending a request and reading its answer.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("could not create an iceoryx2 node: {0}")]
    Node(String),
    #[error(transparent)]
    Open(#[from] OpenError),
    #[error("could not loan {bytes} bytes of shared memory for the request: {detail}")]
    Loan { bytes: usize, detail: String },
    #[error("could not send the request: {0}")]
    Send(String),
    #[error("no answer to request {request_id} within {waited:?}; is the selector still running?")]
    Timeout { request_id: u64, waited: Duration },
    #[error("the selector rejected the request: {0}")]
    Rejected(WireError),
    #[error("the selector's answer is malformed: {0}")]
    Protocol(WireError),
    #[error("waiting for the answer failed: {0}")]
    Wait(String),
}

/// A raw answer: header and payload words.
pub struct RawResponse {
    pub header: ResponseHeader,
    pub payload: Vec<u64>,
}

/// A connection to one selector instance.
pub struct Client {
    ports: ClientPorts,
    // The node must outlive its ports.
    _node: Node<Ipc>,
    options: ClientOptions,
    next_request_id: u64,
}

impl Client {
    /// Connects to `instance`, retrying until `options.connect_timeout`.
    pub fn connect(instance: &str, options: ClientOptions) -> Result<Self, ClientError> {
        let node = NodeBuilder::new()
            .create::<Ipc>()
            .map_err(|e| ClientError::Node(format!("{e:?}")))?;
        let words = options.max_request_bytes.div_ceil(8);
        let start = Instant::now();
        let ports = loop {
            match ClientPorts::open(&node, instance, words) {
                Ok(p) => break p,
                Err(OpenError::NotRunning { .. }) if start.elapsed() < options.connect_timeout => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => return Err(e.into()),
            }
        };
        let next_request_id = (u64::from(std::process::id()) << 32) | 1;
        Ok(Self {
            ports,
            _node: node,
            options,
            next_request_id,
        })
    }

    /// Sends `request` and waits for the ranking.
    pub fn rank(&mut self, request: &RankRequest) -> Result<RankOutcome, ClientError> {
        let id = self.take_request_id();
        let (header, payload) = request.encode(id);
        let raw = self.send_raw(&header, &payload)?;
        let bytes: &[u8] = bytemuck::cast_slice(&raw.payload);
        decode_response(&raw.header, bytes).map_err(|e| match e.code {
            crate::wire::ErrorCode::BadMagic
            | crate::wire::ErrorCode::BadSection
            | crate::wire::ErrorCode::BadShape
                if raw.header.status == 0 =>
            {
                ClientError::Protocol(e)
            }
            _ => ClientError::Rejected(e),
        })
    }

    /// A fresh request id.
    pub fn take_request_id(&mut self) -> u64 {
        let id = self.next_request_id;
        self.next_request_id += 1;
        id
    }

    /// Sends any header and payload (tests use it for malformed requests) and returns the raw
    /// answer.
    pub fn send_raw(
        &mut self,
        header: &RequestHeader,
        payload: &[u64],
    ) -> Result<RawResponse, ClientError> {
        let loan = self
            .ports
            .client
            .loan_slice_uninit(payload.len())
            .map_err(|e| ClientError::Loan {
                bytes: payload.len() * 8,
                detail: format!("{e:?}"),
            })?;
        let mut request = loan.write_from_slice(payload);
        *request.user_header_mut() = *header;
        let pending = request
            .send()
            .map_err(|e| ClientError::Send(format!("{e:?}")))?;
        self.ports
            .request_ready
            .notify()
            .map_err(|e| ClientError::Send(format!("{e:?}")))?;

        let start = Instant::now();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| ClientError::Wait(format!("{e:?}")))?
            {
                return Ok(RawResponse {
                    header: *response.user_header(),
                    payload: response.payload().to_vec(),
                });
            }
            let waited = start.elapsed();
            if waited >= self.options.timeout {
                return Err(ClientError::Timeout {
                    request_id: header.request_id,
                    waited,
                });
            }
            // Wakes on any response of any client; slices of at most 100 ms keep a lost
            // notification from costing the whole timeout.
            let slice = (self.options.timeout - waited).min(Duration::from_millis(100));
            self.ports
                .response_ready
                .timed_wait(|_| {}, slice)
                .map_err(|e| ClientError::Wait(format!("{e:?}")))?;
        }
    }
}
