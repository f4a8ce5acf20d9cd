//! The iceoryx2 ports of a selector instance: QoS, creation on the selector side, opening on the
//! client side. Every operation has its own error type that says what to do.

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use crate::service::{InstanceNameError, ServiceNames};
use crate::wire::{RequestHeader, ResponseHeader};

/// The service type: inter-process, shared memory.
pub type Ipc = ipc::Service;
/// The selector's server port.
pub type RankServer = Server<Ipc, [u64], RequestHeader, [u64], ResponseHeader>;
/// A client's port.
pub type RankClient =
    iceoryx2::port::client::Client<Ipc, [u64], RequestHeader, [u64], ResponseHeader>;

/// Quality of service of an instance, fixed by the selector when it creates the services.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Qos {
    /// Client ports that may connect at once.
    pub max_clients: usize,
    /// Requests one client may have in flight.
    pub max_active_requests_per_client: usize,
    /// Words preallocated per response slice (grows by powers of two when needed).
    pub initial_response_words: usize,
}

impl Default for Qos {
    fn default() -> Self {
        Self {
            max_clients: 16,
            max_active_requests_per_client: 4,
            initial_response_words: 1 << 15,
        }
    }
}

impl Qos {
    /// Nodes (processes) that may use the services: every client plus the selector and slack for
    /// tools that inspect the service.
    fn max_nodes(&self) -> usize {
        self.max_clients + 4
    }
}

/// Why the selector could not create its services.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    #[error(transparent)]
    InstanceName(#[from] InstanceNameError),
    #[error("could not create service {service}: {detail}")]
    Service { service: String, detail: String },
    #[error(
        "could not create the server port of {service}: {detail}. Is another selector already \
         serving this instance? Stop it or pick another --instance"
    )]
    Server { service: String, detail: String },
    #[error("could not create an event port of {service}: {detail}")]
    Event { service: String, detail: String },
}

/// The ports the selector holds.
pub struct SelectorPorts {
    pub names: ServiceNames,
    pub server: RankServer,
    pub request_ready: Listener<Ipc>,
    pub response_ready: Notifier<Ipc>,
}

fn service_name(name: &str) -> ServiceName {
    // Names were validated to [A-Za-z0-9_-] plus our fixed prefix, always a valid service name.
    ServiceName::new(name).expect("validated service name")
}

impl SelectorPorts {
    /// Creates (or re-opens, after a crash left them behind) the three services of `instance`.
    pub fn create(node: &Node<Ipc>, instance: &str, qos: &Qos) -> Result<Self, CreateError> {
        let names = ServiceNames::for_instance(instance)?;
        let service_err = |service: &str| {
            let service = service.to_string();
            move |e: &dyn std::fmt::Debug| CreateError::Service {
                service: service.clone(),
                detail: format!("{e:?}"),
            }
        };
        let rank = node
            .service_builder(&service_name(&names.rank))
            .request_response::<[u64], [u64]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .max_servers(1)
            .max_clients(qos.max_clients)
            .max_nodes(qos.max_nodes())
            .max_active_requests_per_client(qos.max_active_requests_per_client)
            .max_loaned_requests(2)
            .max_response_buffer_size(2)
            .open_or_create()
            .map_err(|e| service_err(&names.rank)(&e))?;
        let server = rank
            .server_builder()
            .initial_max_slice_len(qos.initial_response_words)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| CreateError::Server {
                service: names.rank.clone(),
                detail: format!("{e:?}"),
            })?;

        let event = |name: &str| {
            node.service_builder(&service_name(name))
                .event()
                .max_listeners(qos.max_clients + 2)
                .max_notifiers(qos.max_clients + 2)
                .max_nodes(qos.max_nodes())
                .open_or_create()
                .map_err(|e| service_err(name)(&e))
        };
        let request_events = event(&names.request_ready)?;
        let response_events = event(&names.response_ready)?;
        let event_err = |service: &str| {
            let service = service.to_string();
            move |e: &dyn std::fmt::Debug| CreateError::Event {
                service: service.clone(),
                detail: format!("{e:?}"),
            }
        };
        let request_ready = request_events
            .listener_builder()
            .create()
            .map_err(|e| event_err(&names.request_ready)(&e))?;
        let response_ready = response_events
            .notifier_builder()
            .create()
            .map_err(|e| event_err(&names.response_ready)(&e))?;
        Ok(Self {
            names,
            server,
            request_ready,
            response_ready,
        })
    }
}

/// Why a client could not connect.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error(transparent)]
    InstanceName(#[from] InstanceNameError),
    #[error("no selector is serving instance {instance:?} ({detail}); start one with `amf-selector serve --instance {instance}`")]
    NotRunning { instance: String, detail: String },
    #[error("could not create a port of {service}: {detail}")]
    Port { service: String, detail: String },
}

/// The ports a client holds.
pub struct ClientPorts {
    pub names: ServiceNames,
    pub client: RankClient,
    pub request_ready: Notifier<Ipc>,
    pub response_ready: Listener<Ipc>,
}

impl ClientPorts {
    /// Opens the services of `instance`; `initial_request_words` sizes the request slices.
    pub fn open(
        node: &Node<Ipc>,
        instance: &str,
        initial_request_words: usize,
    ) -> Result<Self, OpenError> {
        let names = ServiceNames::for_instance(instance)?;
        let not_running = |e: &dyn std::fmt::Debug| OpenError::NotRunning {
            instance: instance.to_string(),
            detail: format!("{e:?}"),
        };
        let port_err = |service: &str, e: &dyn std::fmt::Debug| OpenError::Port {
            service: service.to_string(),
            detail: format!("{e:?}"),
        };
        let rank = node
            .service_builder(&service_name(&names.rank))
            .request_response::<[u64], [u64]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .open()
            .map_err(|e| not_running(&e))?;
        let client = rank
            .client_builder()
            .initial_max_slice_len(initial_request_words.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| port_err(&names.rank, &e))?;
        let request_events = node
            .service_builder(&service_name(&names.request_ready))
            .event()
            .open()
            .map_err(|e| not_running(&e))?;
        let response_events = node
            .service_builder(&service_name(&names.response_ready))
            .event()
            .open()
            .map_err(|e| not_running(&e))?;
        let request_ready = request_events
            .notifier_builder()
            .create()
            .map_err(|e| port_err(&names.request_ready, &e))?;
        let response_ready = response_events
            .listener_builder()
            .create()
            .map_err(|e| port_err(&names.response_ready, &e))?;
        Ok(Self {
            names,
            client,
            request_ready,
            response_ready,
        })
    }
}
