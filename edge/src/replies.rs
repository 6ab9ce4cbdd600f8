//! Command replies leave the edge on a thread of their own, never on the select loop.
//!
//! Zenoh 1.x sends a reply with the congestion control of the query it answers, so a client
//! that queries with `Block` and then reads slowly (or a router stuck behind such a client)
//! holds whoever sends the reply, until zenoh gives up on the link (5 s by default). On the
//! edge's select loop that held everything else with it: the watchdog, the frames, the other
//! commands. The flood fault test (`tests/tests/faults.rs`) saw exactly that: frame rate from
//! 2.0 to 0.8 Hz, the controller's commands unanswered for 5 s, the edge's CPU flat.
//!
//! The loop seals a reply and hands it here with [`Replier::send`], which never waits. While
//! [`REPLY_QUEUE`] replies are waiting the loop stops taking commands ([`Replier::has_room`]),
//! so commands wait in zenoh instead; heartbeats then stop reaching the loop as well, and the
//! watchdog, which keeps running, holds the crane. A slow client costs at most itself.

use std::sync::mpsc as std_mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use zenoh::Wait as _;
use zenoh::key_expr::KeyExpr;
use zenoh::query::Query;

/// Replies that may wait for the network before the loop stops taking commands.
pub const REPLY_QUEUE: usize = 256;

/// How long [`Replier::finish`] waits for the replies still queued at shutdown.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

/// A reply the loop could not hand over.
#[derive(Debug, thiserror::Error)]
pub enum ReplyError {
    #[error("{REPLY_QUEUE} command replies are already waiting for the network")]
    Full,
    #[error("the reply thread has stopped")]
    Stopped,
}

struct Pending {
    query: Query,
    payload: Vec<u8>,
}

/// The sending end of the reply thread.
pub struct Replier {
    tx: Option<tokio::sync::mpsc::Sender<Pending>>,
    done: std_mpsc::Receiver<u64>,
    thread: Option<JoinHandle<()>>,
}

impl Replier {
    /// Starts the thread that replies on `key` (the queryable's own key expression).
    pub fn spawn(key: KeyExpr<'static>) -> std::io::Result<Self> {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<Pending>(REPLY_QUEUE);
        let (done_tx, done) = std_mpsc::sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("command replies".to_owned())
            .spawn(move || {
                let mut sent = 0_u64;
                while let Some(Pending { query, payload }) = rx.blocking_recv() {
                    match query.reply(key.clone(), payload).wait() {
                        Ok(()) => sent += 1,
                        Err(e) => tracing::warn!("command reply not sent: {e}"),
                    }
                    // Dropping the query sends its final response, which may wait as well.
                    drop(query);
                }
                let _ = done_tx.send(sent);
            })?;
        Ok(Self {
            tx: Some(tx),
            done,
            thread: Some(thread),
        })
    }

    /// Whether one more reply fits without waiting.
    pub fn has_room(&self) -> bool {
        self.tx.as_ref().is_some_and(|tx| tx.capacity() > 0)
    }

    /// Queues `payload` as the reply to `query`; never waits.
    pub fn send(&self, query: Query, payload: Vec<u8>) -> Result<(), ReplyError> {
        use tokio::sync::mpsc::error::TrySendError;
        let tx = self.tx.as_ref().ok_or(ReplyError::Stopped)?;
        tx.try_send(Pending { query, payload })
            .map_err(|e| match e {
                TrySendError::Full(_) => ReplyError::Full,
                TrySendError::Closed(_) => ReplyError::Stopped,
            })
    }

    /// Lets the queued replies leave, waiting at most [`FLUSH_TIMEOUT`]; returns how many
    /// replies the thread sent over its life, or `None` when it did not finish in time.
    pub fn finish(mut self) -> Option<u64> {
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
    async fn replies_leave_from_the_thread_and_are_flushed_at_finish() {
        let session = local_session().await;
        let key: KeyExpr<'static> = "loggrip/test/m/command".try_into().unwrap();
        let queryable = session.declare_queryable(key.clone()).await.unwrap();
        let replier = Replier::spawn(key.clone()).unwrap();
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
            assert!(replier.has_room());
            replier.send(query, [&b"re:"[..], &asked].concat()).unwrap();
        }
        let mut got = Vec::new();
        for ask in asks {
            got.push(ask.await.unwrap());
        }
        got.sort();
        assert_eq!(
            got,
            vec![b"re:\0".to_vec(), b"re:\x01".to_vec(), b"re:\x02".to_vec()]
        );
        assert_eq!(
            tokio::task::spawn_blocking(|| replier.finish())
                .await
                .unwrap(),
            Some(3)
        );
        session.close().await.unwrap();
    }
}
