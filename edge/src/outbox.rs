//! Command replies and events leave the edge on a thread of their own, never on the select
//! loop.
//!
//! Both go with `Block` congestion control (replies with their query's, which is `Block` for our
//! commands in zenoh 1.x; events because they are the audit trail), so a client that reads
//! slowly, or a router stuck behind one, holds whoever sends them until zenoh gives up on the
//! link (5 s by default). On the edge's select loop that held everything else with it: the
//! watchdog, the frames, the crane's directives. The flood fault test (`tests/tests/faults.rs`)
//! saw exactly that, once with the replies alone on the thread: every refused command also
//! makes a `CommandRejected` event, and those still went out from the loop (frame rate 1.8 Hz
//! before the flood and 0.4 Hz during it, the edge's CPU falling from 63 to 32 %).
//!
//! The loop seals a message and hands it here, which never waits but for an essential event
//! on a full queue. While fewer than [`RESERVED`] places are free the loop takes no command
//! ([`Outbox::takes_commands`]): commands wait in zenoh instead, heartbeats behind them, and the
//! watchdog, which keeps running, holds the crane. A rejection event that finds the queue full
//! is dropped and counted ([`Outbox::dropped_rejections`]): the sender has its reply, and the
//! edge's audit log its record.

use std::sync::mpsc as std_mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::mpsc::error::TrySendError;
use zenoh::Wait as _;
use zenoh::key_expr::KeyExpr;
use zenoh::pubsub::Publisher;
use zenoh::query::Query;

/// Messages that may wait for the network.
pub const QUEUE: usize = 1024;

/// Places kept free for events: the loop stops taking commands below this many.
pub const RESERVED: usize = 128;

/// How long [`Outbox::finish`] waits for the messages still queued at shutdown.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

/// A message the outbox could not take.
#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    #[error("{QUEUE} messages are already waiting for the network")]
    Full,
    #[error("the outbox thread has stopped")]
    Stopped,
}

/// Whether an event may be dropped when the queue is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// Mode, control, grip and candidate changes: waited for, never dropped.
    Essential,
    /// A refused command: its sender has the reply, the audit log the record.
    Rejection,
}

enum Outgoing {
    Reply { query: Query, payload: Vec<u8> },
    Event { payload: Vec<u8> },
}

/// What the outbox thread sent over its life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sent {
    pub replies: u64,
    pub events: u64,
}

/// The sending end of the outbox thread.
pub struct Outbox {
    tx: Option<tokio::sync::mpsc::Sender<Outgoing>>,
    done: std_mpsc::Receiver<Sent>,
    thread: Option<JoinHandle<()>>,
    dropped_rejections: u64,
}

impl Outbox {
    /// Starts the thread: replies on `reply_key` (the command queryable's own key expression),
    /// events through `events`.
    pub fn spawn(reply_key: KeyExpr<'static>, events: Publisher<'static>) -> std::io::Result<Self> {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<Outgoing>(QUEUE);
        let (done_tx, done) = std_mpsc::sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("edge outbox".to_owned())
            .spawn(move || {
                let mut sent = Sent::default();
                while let Some(out) = rx.blocking_recv() {
                    match out {
                        Outgoing::Reply { query, payload } => {
                            match query.reply(reply_key.clone(), payload).wait() {
                                Ok(()) => sent.replies += 1,
                                Err(e) => tracing::warn!("command reply not sent: {e}"),
                            }
                            // Dropping the query sends its final response, which may wait too.
                            drop(query);
                        }
                        Outgoing::Event { payload } => match events.put(payload).wait() {
                            Ok(()) => sent.events += 1,
                            Err(e) => {
                                tracing::warn!("event not published on {}: {e}", events.key_expr());
                            }
                        },
                    }
                }
                let _ = done_tx.send(sent);
            })?;
        Ok(Self {
            tx: Some(tx),
            done,
            thread: Some(thread),
            dropped_rejections: 0,
        })
    }

    fn free(&self) -> usize {
        self.tx
            .as_ref()
            .map_or(0, tokio::sync::mpsc::Sender::capacity)
    }

    /// Whether the loop may take another command: more than [`RESERVED`] places free.
    pub fn takes_commands(&self) -> bool {
        self.free() > RESERVED
    }

    /// Rejection events dropped so far because the queue was full.
    pub fn dropped_rejections(&self) -> u64 {
        self.dropped_rejections
    }

    /// Queues `payload` as the reply to `query`; never waits.
    pub fn reply(&self, query: Query, payload: Vec<u8>) -> Result<(), OutboxError> {
        let tx = self.tx.as_ref().ok_or(OutboxError::Stopped)?;
        tx.try_send(Outgoing::Reply { query, payload })
            .map_err(|e| match e {
                TrySendError::Full(_) => OutboxError::Full,
                TrySendError::Closed(_) => OutboxError::Stopped,
            })
    }

    /// Queues an event. A rejection finding the queue full is dropped and counted; an
    /// essential event then waits for a place (the loop takes no commands long before).
    pub async fn event(&mut self, payload: Vec<u8>, kind: EventKind) -> Result<(), OutboxError> {
        let tx = self.tx.as_ref().ok_or(OutboxError::Stopped)?;
        match tx.try_send(Outgoing::Event { payload }) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(out)) => match kind {
                EventKind::Rejection => {
                    self.dropped_rejections += 1;
                    Ok(())
                }
                EventKind::Essential => tx.send(out).await.map_err(|_| OutboxError::Stopped),
            },
            Err(TrySendError::Closed(_)) => Err(OutboxError::Stopped),
        }
    }

    /// Lets the queued messages leave, waiting at most [`FLUSH_TIMEOUT`]; returns what the
    /// thread sent over its life, or `None` when it did not finish in time.
    pub fn finish(mut self) -> Option<Sent> {
        self.tx = None;
        let sent = self.done.recv_timeout(FLUSH_TIMEOUT).ok()?;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        Some(sent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A peer on loopback only, multicast scouting off (`loggrip_net::zenoh_config`).
    async fn local_session() -> zenoh::Session {
        loggrip_net::open_session(&loggrip_common::cli::ZenohArgs::default())
            .await
            .unwrap()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn replies_and_events_leave_from_the_thread_and_are_flushed_at_finish() {
        let session = local_session().await;
        let key: KeyExpr<'static> = "loggrip/test/m/command".try_into().unwrap();
        let events_key = "loggrip/test/m/events";
        let queryable = session.declare_queryable(key.clone()).await.unwrap();
        let heard = session.declare_subscriber(events_key).await.unwrap();
        let publisher = session.declare_publisher(events_key).await.unwrap();
        let mut outbox = Outbox::spawn(key.clone(), publisher).unwrap();
        let asks: Vec<_> = (0..3_u8)
            .map(|i| {
                let (session, key) = (session.clone(), key.clone());
                tokio::spawn(async move {
                    let replies = session
                        .get(key)
                        .payload(vec![i])
                        .timeout(Duration::from_secs(5))
                        .await
                        .unwrap();
                    let reply = replies.recv_async().await.unwrap();
                    reply.result().unwrap().payload().to_bytes().into_owned()
                })
            })
            .collect();
        for _ in 0..3 {
            let query = queryable.recv_async().await.unwrap();
            let asked = query.payload().unwrap().to_bytes().into_owned();
            assert!(outbox.takes_commands());
            outbox.reply(query, [&b"re:"[..], &asked].concat()).unwrap();
            outbox
                .event([&b"ev:"[..], &asked].concat(), EventKind::Rejection)
                .await
                .unwrap();
        }
        outbox
            .event(b"mode".to_vec(), EventKind::Essential)
            .await
            .unwrap();
        let mut got = Vec::new();
        for ask in asks {
            got.push(ask.await.unwrap());
        }
        got.sort();
        assert_eq!(
            got,
            vec![b"re:\0".to_vec(), b"re:\x01".to_vec(), b"re:\x02".to_vec()]
        );
        let mut events = Vec::new();
        for _ in 0..4 {
            let sample = tokio::time::timeout(Duration::from_secs(5), heard.recv_async())
                .await
                .expect("an event within 5 s")
                .unwrap();
            events.push(sample.payload().to_bytes().into_owned());
        }
        // In the order queued: the essential event, queued last, arrives last.
        assert_eq!(events.last().unwrap(), b"mode");
        assert_eq!(outbox.dropped_rejections(), 0);
        assert_eq!(
            tokio::task::spawn_blocking(|| outbox.finish())
                .await
                .unwrap(),
            Some(Sent {
                replies: 3,
                events: 4
            })
        );
        session.close().await.unwrap();
    }
}
