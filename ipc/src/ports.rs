//! Typed ports over the catalogue: a publisher with its event notifier, a subscriber with
//! its event listener (attachable to a WaitSet), for fixed-size messages and for byte
//! slices with a user header (frames, weights).

use std::fmt::Debug;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::header::payload_header::PayloadHeader;

use crate::catalogue::Stream;

/// A port could not be opened, or a message could not be sent or received; names the
/// stream.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error("opening `{stream}`: {message}")]
    Open {
        stream: &'static str,
        message: String,
    },
    #[error("sending on `{stream}`: {message}")]
    Send {
        stream: &'static str,
        message: String,
    },
    #[error("receiving on `{stream}`: {message}")]
    Receive {
        stream: &'static str,
        message: String,
    },
    #[error("sending on `{stream}`: the source has {got} bytes, its rows need {needed}")]
    Short {
        stream: &'static str,
        needed: usize,
        got: usize,
    },
}

fn open_err(stream: Stream, e: impl Debug) -> PortError {
    PortError::Open {
        stream: stream.name(),
        message: format!("{e:?}"),
    }
}

fn send_err(stream: Stream, e: impl Debug) -> PortError {
    PortError::Send {
        stream: stream.name(),
        message: format!("{e:?}"),
    }
}

fn receive_err(stream: Stream, e: impl Debug) -> PortError {
    PortError::Receive {
        stream: stream.name(),
        message: format!("{e:?}"),
    }
}

fn service_name(stream: Stream) -> Result<ServiceName, PortError> {
    ServiceName::new(stream.name()).map_err(|e| open_err(stream, e))
}

fn events(node: &Node<ipc::Service>, stream: Stream) -> Result<PortFactoryEvent, PortError> {
    node.service_builder(&service_name(stream)?)
        .event()
        .max_notifiers(stream.qos().max_publishers.max(2) + 2)
        .max_listeners(stream.qos().max_subscribers.max(2) + 2)
        .open_or_create()
        .map_err(|e| open_err(stream, e))
}

type PortFactoryEvent = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

macro_rules! pubsub {
    ($node:expr, $stream:expr, $payload:ty, $header:ty) => {{
        let q = $stream.qos();
        $node
            .service_builder(&service_name($stream)?)
            .publish_subscribe::<$payload>()
            .user_header::<$header>()
            .history_size(q.history)
            .subscriber_max_buffer_size(q.buffer.max(q.history))
            .enable_safe_overflow(q.safe_overflow)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .open_or_create()
            .map_err(|e| open_err($stream, e))
    }};
}

/// Publishes fixed-size messages of one stream and wakes its subscribers.
pub struct Sender<T: Debug + ZeroCopySend + Copy + 'static> {
    stream: Stream,
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Sender<T> {
    pub fn open(node: &Node<ipc::Service>, stream: Stream) -> Result<Self, PortError> {
        let service = pubsub!(node, stream, T, ())?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| open_err(stream, e))?;
        let notifier = events(node, stream)?
            .notifier_builder()
            .create()
            .map_err(|e| open_err(stream, e))?;
        Ok(Self {
            stream,
            publisher,
            notifier,
        })
    }

    /// Writes `value` into a loaned sample, sends it and notifies.
    pub fn send(&self, value: &T) -> Result<(), PortError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| send_err(self.stream, e))?;
        sample
            .write_payload(*value)
            .send()
            .map_err(|e| send_err(self.stream, e))?;
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| send_err(self.stream, e))
    }
}

/// Publishes byte slices with a user header (frames, weights).
pub struct SliceSender<H: Debug + ZeroCopySend + Copy + Default + 'static> {
    stream: Stream,
    publisher: Publisher<ipc::Service, [u8], H>,
    notifier: Notifier<ipc::Service>,
}

impl<H: Debug + ZeroCopySend + Copy + Default + 'static> SliceSender<H> {
    /// `max_len`: the largest payload, allocated up front (static allocation).
    pub fn open(
        node: &Node<ipc::Service>,
        stream: Stream,
        max_len: usize,
    ) -> Result<Self, PortError> {
        let service = pubsub!(node, stream, [u8], H)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| open_err(stream, e))?;
        let notifier = events(node, stream)?
            .notifier_builder()
            .create()
            .map_err(|e| open_err(stream, e))?;
        Ok(Self {
            stream,
            publisher,
            notifier,
        })
    }

    /// Copies `bytes` into a loan (straight into the uninitialised memory: a loan of
    /// initialised bytes would first zero all of it, a second pass over a 4.7 MB frame)
    /// and holds it until [`FilledLoan::send`]. Filled ahead of its moment, a large frame
    /// keeps the copy's memory traffic out of the hop: sent right after its copy, a
    /// 4.7 MB frame arrived 4–21 µs later (docs/BENCHMARKS.md, IPC).
    pub fn loan_copy(&self, bytes: &[u8]) -> Result<FilledLoan<'_, H>, PortError> {
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| send_err(self.stream, e))?;
        Ok(FilledLoan {
            sender: self,
            sample: sample.write_from_slice(bytes),
        })
    }

    /// Copies `rows` rows of `row` bytes, each `stride` bytes after the one before in
    /// `src` (a camera buffer's padded rows), packed into an uninitialised loan: one copy,
    /// as [`SliceSender::loan_copy`] for packed rows. `src` too short gives
    /// [`PortError::Short`].
    pub fn loan_rows(
        &self,
        src: &[u8],
        row: usize,
        stride: usize,
        rows: usize,
    ) -> Result<FilledLoan<'_, H>, PortError> {
        let needed = if rows == 0 {
            0
        } else {
            (rows - 1) * stride + row
        };
        if stride < row || src.len() < needed {
            return Err(PortError::Short {
                stream: self.stream.name(),
                needed,
                got: src.len(),
            });
        }
        if stride == row {
            return self.loan_copy(&src[..row * rows]);
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(row * rows)
            .map_err(|e| send_err(self.stream, e))?;
        for (dst, line) in sample
            .payload_mut()
            .chunks_exact_mut(row)
            .zip(src.chunks(stride))
        {
            for (d, s) in dst.iter_mut().zip(&line[..row]) {
                d.write(*s);
            }
        }
        // SAFETY: every byte of the payload was written above: `rows` chunks of `row`,
        // each from a source line of at least `row` bytes (checked against `needed`).
        let sample = unsafe { sample.assume_init() };
        Ok(FilledLoan {
            sender: self,
            sample,
        })
    }

    /// Copies `bytes` into a loan, sends and notifies.
    pub fn send_copy(&self, header: H, bytes: &[u8]) -> Result<(), PortError> {
        self.loan_copy(bytes)?.send(header)
    }

    /// Loans `len` bytes (zeroed), lets `fill` write the payload in place (and finish
    /// the header, e.g. its stamp), sends and notifies.
    pub fn send_with(
        &self,
        mut header: H,
        len: usize,
        fill: impl FnOnce(&mut [u8], &mut H),
    ) -> Result<(), PortError> {
        let mut sample = self
            .publisher
            .loan_slice(len)
            .map_err(|e| send_err(self.stream, e))?;
        fill(sample.payload_mut(), &mut header);
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| send_err(self.stream, e))?;
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| send_err(self.stream, e))
    }

    pub fn update_connections(&self) -> Result<(), PortError> {
        self.publisher
            .update_connections()
            .map_err(|e| send_err(self.stream, e))
    }
}

/// A payload already written into shared memory, waiting to be sent; dropped unsent,
/// the memory goes back to the publisher.
pub struct FilledLoan<'a, H: Debug + ZeroCopySend + Copy + Default + 'static> {
    sender: &'a SliceSender<H>,
    sample: SampleMut<ipc::Service, [u8], H>,
}

impl<H: Debug + ZeroCopySend + Copy + Default + 'static> FilledLoan<'_, H> {
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sends with `header` (stamp it just before) and notifies.
    pub fn send(mut self, header: H) -> Result<(), PortError> {
        let stream = self.sender.stream;
        *self.sample.user_header_mut() = header;
        self.sample.send().map_err(|e| send_err(stream, e))?;
        self.sender
            .notifier
            .notify()
            .map(|_| ())
            .map_err(|e| send_err(stream, e))
    }
}

/// Subscribes to fixed-size messages; attach it to a WaitSet, then [`Self::drain`].
pub struct Receiver<T: Debug + ZeroCopySend + Copy + 'static> {
    stream: Stream,
    config: iceoryx2::config::Config,
    service: PubSubFactory<T, ()>,
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
}

/// Subscribes to byte slices with a user header.
pub struct SliceReceiver<H: Debug + ZeroCopySend + Copy + 'static> {
    stream: Stream,
    config: iceoryx2::config::Config,
    service: PubSubFactory<[u8], H>,
    subscriber: Subscriber<ipc::Service, [u8], H>,
    listener: Listener<ipc::Service>,
}

type PubSubFactory<P, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, H>;

macro_rules! receiver_common {
    ($name:ident, $bound:ident, $payload:ty, $header:ty) => {
        impl<$bound: Debug + ZeroCopySend + Copy + 'static> $name<$bound> {
            pub fn open(node: &Node<ipc::Service>, stream: Stream) -> Result<Self, PortError> {
                let service = pubsub!(node, stream, $payload, $header)?;
                let subscriber = service
                    .subscriber_builder()
                    .create()
                    .map_err(|e| open_err(stream, e))?;
                let listener = events(node, stream)?
                    .listener_builder()
                    .create()
                    .map_err(|e| open_err(stream, e))?;
                Ok(Self {
                    stream,
                    config: node.config().clone(),
                    service,
                    subscriber,
                    listener,
                })
            }

            /// Consumes the pending wake-ups (after the WaitSet woke for this port).
            pub fn clear_events(&self) -> Result<(), PortError> {
                self.listener
                    .try_wait(|_| {})
                    .map(|_| ())
                    .map_err(|e| receive_err(self.stream, e))
            }

            /// The newest pending sample, and how many older ones it replaced.
            #[allow(clippy::type_complexity)]
            pub fn latest(
                &self,
            ) -> Result<(Option<Sample<ipc::Service, $payload, $header>>, u64), PortError> {
                let mut last = None;
                let mut replaced = 0;
                while let Some(s) = self
                    .subscriber
                    .receive()
                    .map_err(|e| receive_err(self.stream, e))?
                {
                    if last.is_some() {
                        replaced += 1;
                    }
                    last = Some(s);
                }
                Ok((last, replaced))
            }

            /// After a wake-up: consumes the wake-ups and returns the newest sample (older
            /// pending ones are dropped; a consumer counts them from `seq` gaps).
            #[allow(clippy::type_complexity)]
            pub fn newest(
                &self,
            ) -> Result<Option<Sample<ipc::Service, $payload, $header>>, PortError> {
                self.clear_events()?;
                Ok(self.latest()?.0)
            }

            /// The next pending sample, oldest first.
            #[allow(clippy::type_complexity)]
            pub fn next(
                &self,
            ) -> Result<Option<Sample<ipc::Service, $payload, $header>>, PortError> {
                self.subscriber
                    .receive()
                    .map_err(|e| receive_err(self.stream, e))
            }
        }

        impl<$bound: Debug + ZeroCopySend + Copy + 'static> FileDescriptorBased for $name<$bound> {
            fn file_descriptor(&self) -> &FileDescriptor {
                self.listener.file_descriptor()
            }
        }

        impl<$bound: Debug + ZeroCopySend + Copy + 'static> SynchronousMultiplexing
            for $name<$bound>
        {
        }

        impl<$bound: Debug + ZeroCopySend + Copy + 'static> Debug for $name<$bound> {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{}({})", stringify!($name), self.stream.name())
            }
        }
    };
}

receiver_common!(Receiver, T, T, ());
receiver_common!(SliceReceiver, H, [u8], H);

/// Which publisher of a stream a stage follows. A stream has one upstream stage; a second
/// publisher on the domain (a buggy or hostile peer, a forgotten test tool) must neither
/// feed the chain nor, by sending after it, make the upstream's samples drop. The first
/// publisher heard is followed; another is taken on once the followed one has left the
/// service (a restarted upstream stage is a new publisher, and the supervisor removes the
/// dead one's before it starts the new one), or at once when the stage
/// [`Follow::refuse`]s the followed one's sample (so a peer that sends garbage never
/// holds the stream). With [`Follow::upstream`], only a publisher of a node of one of the
/// given names (the stages that publish the stream) is taken on: a peer that joins as the
/// upstream ends, or before it starts, is not. Samples of the others are counted
/// ([`Follow::take_foreign`]) and dropped.
#[derive(Debug, Clone, Default)]
pub struct Follow {
    publisher: Option<u128>,
    switched: bool,
    foreign: u64,
    upstream: &'static [&'static str],
    /// Publishers already looked up: whether their node is an upstream one.
    vetted: Vec<(u128, bool)>,
}

/// How many publishers a [`Follow`] remembers having looked up.
const VETTED_KEPT: usize = 32;

impl Follow {
    /// Follows whichever publisher is heard first.
    pub fn new() -> Self {
        Self::default()
    }

    /// Follows only publishers of nodes named one of `names` (a stage's node is named
    /// after the stage).
    pub fn upstream(names: &'static [&'static str]) -> Self {
        Self {
            upstream: names,
            ..Self::default()
        }
    }

    /// Whether a sample of `publisher` is the followed stream's, taking `publisher` on
    /// when none is followed or the followed one is no longer `connected`, and its node's
    /// name (`node_name`, looked up once per publisher) is an upstream one.
    fn admit(
        &mut self,
        publisher: u128,
        connected: impl FnOnce(u128) -> bool,
        node_name: impl FnOnce() -> Option<String>,
    ) -> bool {
        if self.publisher == Some(publisher) {
            return true;
        }
        if self.publisher.is_some_and(connected) {
            return false;
        }
        let upstream = match self.vetted.iter().find(|(p, _)| *p == publisher) {
            Some(&(_, ok)) => ok,
            None => {
                let ok = self.upstream.is_empty()
                    || node_name().is_some_and(|n| self.upstream.contains(&n.as_str()));
                if self.vetted.len() == VETTED_KEPT {
                    self.vetted.clear();
                }
                self.vetted.push((publisher, ok));
                ok
            }
        };
        if upstream {
            self.publisher = Some(publisher);
            self.switched = true;
        }
        upstream
    }

    /// The last sample taken was bad: its publisher is no longer followed.
    pub fn refuse(&mut self) {
        self.publisher = None;
    }

    /// Whether the followed publisher changed since the last call (its sequence numbers
    /// start anew).
    pub fn take_switched(&mut self) -> bool {
        std::mem::take(&mut self.switched)
    }

    /// Samples of publishers not followed, since the last call.
    pub fn take_foreign(&mut self) -> u64 {
        std::mem::take(&mut self.foreign)
    }
}

macro_rules! receiver_followed {
    ($name:ident, $bound:ident, $payload:ty, $header:ty) => {
        impl<$bound: Debug + ZeroCopySend + Copy + 'static> $name<$bound> {
            /// After a wake-up: the newest pending sample of the followed publisher (older
            /// ones of it are dropped: a consumer counts them from `seq` gaps); every other
            /// publisher's samples are counted in `follow` and dropped.
            #[allow(clippy::type_complexity)]
            pub fn newest_followed(
                &self,
                follow: &mut Follow,
            ) -> Result<Option<Sample<ipc::Service, $payload, $header>>, PortError> {
                self.clear_events()?;
                let mut newest = None;
                while let Some(s) = self.next_followed(follow)? {
                    newest = Some(s);
                }
                Ok(newest)
            }

            /// The next pending sample of the followed publisher, oldest first (others'
            /// are counted in `follow` and dropped).
            #[allow(clippy::type_complexity)]
            pub fn next_followed(
                &self,
                follow: &mut Follow,
            ) -> Result<Option<Sample<ipc::Service, $payload, $header>>, PortError> {
                while let Some(s) = self
                    .subscriber
                    .receive()
                    .map_err(|e| receive_err(self.stream, e))?
                {
                    if follow.admit(
                        s.header().publisher_id().value(),
                        |p| self.has_publisher(p),
                        || self.node_name(s.header().node_id()),
                    ) {
                        return Ok(Some(s));
                    }
                    follow.foreign += 1;
                }
                Ok(None)
            }

            /// The name of the live node `id`.
            fn node_name(&self, id: iceoryx2::identifiers::UniqueNodeId) -> Option<String> {
                let mut name = None;
                let _ = Node::<ipc::Service>::list(&self.config, |state| {
                    if let NodeState::Alive(view) = state
                        && *view.id() == id
                    {
                        name = view
                            .details()
                            .as_ref()
                            .map(|d| d.name().as_str().to_string());
                        return CallbackProgression::Stop;
                    }
                    CallbackProgression::Continue
                });
                name
            }

            /// Whether the publisher of id `publisher` is still on the service.
            fn has_publisher(&self, publisher: u128) -> bool {
                let mut found = false;
                self.service.dynamic_config().list_publishers(|p| {
                    found = p.publisher_id.value() == publisher;
                    if found {
                        CallbackProgression::Stop
                    } else {
                        CallbackProgression::Continue
                    }
                });
                found
            }
        }
    };
}

receiver_followed!(Receiver, T, T, ());
receiver_followed!(SliceReceiver, H, [u8], H);
