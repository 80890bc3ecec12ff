//! gatelight-ipc: how the stage processes talk (issue 6).
//!
//! What belongs here: every message type (`#[repr(C)]`, `ZeroCopySend`, pinned type
//! names, versioned headers with sequence numbers and per-stage stamps), the service
//! catalogue (names under a domain, QoS per stream, paired event services, static
//! allocation sized by config), and typed ports over iceoryx2. Nothing here knows about
//! PencilNet or the file formats: this crate only moves bytes with a known layout.
