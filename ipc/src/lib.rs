//! gatelight-ipc: how the stage processes talk.
//!
//! - [`messages`]: every message type (`#[repr(C)]`, `ZeroCopySend`, pinned type names,
//!   versioned headers with sequence numbers and per-stage stamps);
//! - [`catalogue`]: every service's name and QoS;
//! - [`domain`]: the iceoryx2 prefix per deployment and per test;
//! - [`ports`]: typed publishers and subscribers with their paired event services;
//! - [`histogram`]: latency without allocation;
//!
//! Nothing here knows about PencilNet or the file formats: this crate only moves bytes
//! with a known layout.

pub mod catalogue;
pub mod domain;
pub mod histogram;
pub mod messages;
pub mod ports;

pub use catalogue::{Qos, Stream};
pub use domain::{Domain, DomainError};
pub use ports::{FilledLoan, Follow, PortError, Receiver, Sender, SliceReceiver, SliceSender};
