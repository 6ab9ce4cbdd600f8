//! Replay protection: per operator session (operator id, operator epoch) a sliding window of
//! the sequence numbers seen, and the reply given to each of them.
//!
//! The reply cache covers exactly the window. A command retried with the same sequence number
//! (the reply was lost) gets the identical stored reply and is never executed twice, as long as
//! it comes within the retry period of the first receipt (the authority's
//! `AuthorityConfig::retry_window`, on the edge's clock). The same bytes later, a *different*
//! command under a sequence number already seen, are a replay (a capture sent again, or a
//! forgery) and refused as `Replayed`; a sequence number below the window is refused as
//! `OutOfOrder`.

use std::collections::HashMap;
use std::time::Instant;

use loggrip_common::protocol::operator_to_edge::{Command, CommandReply};
use loggrip_common::protocol::{OperatorId, SessionEpoch};

/// Width of the replay window (sequence numbers), the width of its bitmap.
pub const REPLAY_WINDOW: u64 = 64;

/// One operator session: the operator's id and the epoch its envelopes carry.
pub type SessionKey = (OperatorId, SessionEpoch);

/// A command as first received and the reply it got.
#[derive(Clone, Debug, PartialEq)]
pub struct Answered {
    pub command: Command,
    pub reply: CommandReply,
    /// When it was first received (edge clock).
    pub at: Instant,
}

/// What the window says about a sequence number.
#[derive(Clone, Debug, PartialEq)]
pub enum SeqCheck {
    /// Never seen: process it, then [`ReplayGuard::record`] the reply.
    Fresh,
    /// Seen before: the command, the reply given then and when it was received (`None` cannot
    /// happen for a number marked seen, but is handled as a plain replay).
    Replayed(Option<Answered>),
    /// Older than the window.
    OutOfOrder { newest_seq: u64 },
}

#[derive(Clone, Debug)]
struct Window {
    /// Highest sequence number recorded (0: none yet).
    newest_seq: u64,
    /// Bit `i` set: `newest_seq - i` was recorded.
    seen: u64,
    replies: HashMap<u64, Answered>,
    last_used: Instant,
}

impl Window {
    fn new(now: Instant) -> Self {
        Self {
            newest_seq: 0,
            seen: 0,
            replies: HashMap::new(),
            last_used: now,
        }
    }

    fn check(&self, seq: u64) -> SeqCheck {
        if seq > self.newest_seq || self.newest_seq == 0 {
            return SeqCheck::Fresh;
        }
        let back = self.newest_seq - seq;
        if back >= REPLAY_WINDOW {
            return SeqCheck::OutOfOrder {
                newest_seq: self.newest_seq,
            };
        }
        if self.seen & (1 << back) == 0 {
            SeqCheck::Fresh
        } else {
            SeqCheck::Replayed(self.replies.get(&seq).cloned())
        }
    }

    fn record(&mut self, seq: u64, answered: Answered) {
        if seq > self.newest_seq {
            let shift = seq - self.newest_seq;
            self.seen = if shift >= REPLAY_WINDOW {
                0
            } else {
                self.seen << shift
            };
            self.seen |= 1;
            self.newest_seq = seq;
            let newest = self.newest_seq;
            self.replies.retain(|s, _| newest - *s < REPLAY_WINDOW);
        } else {
            let back = self.newest_seq - seq;
            if back >= REPLAY_WINDOW {
                return;
            }
            self.seen |= 1 << back;
        }
        self.replies.insert(seq, answered);
    }
}

/// The replay windows of all operator sessions heard, bounded in number.
#[derive(Clone, Debug)]
pub struct ReplayGuard {
    windows: HashMap<SessionKey, Window>,
    max_sessions: usize,
}

impl ReplayGuard {
    pub fn new(max_sessions: usize) -> Self {
        Self {
            windows: HashMap::new(),
            max_sessions: max_sessions.max(1),
        }
    }

    /// Classifies `seq` of session `key` without changing anything.
    pub fn check(&self, key: &SessionKey, seq: u64) -> SeqCheck {
        self.windows
            .get(key)
            .map_or(SeqCheck::Fresh, |w| w.check(seq))
    }

    /// Records that `seq` of `key` carried `command` and was answered with `reply`. When a new session does not fit,
    /// the least recently used one other than `pinned` (the controlling session) is dropped.
    pub fn record(
        &mut self,
        key: &SessionKey,
        seq: u64,
        command: Command,
        reply: CommandReply,
        now: Instant,
        pinned: Option<&SessionKey>,
    ) {
        if !self.windows.contains_key(key) && self.windows.len() >= self.max_sessions {
            let victim = self
                .windows
                .iter()
                .filter(|(k, _)| Some(*k) != pinned)
                .min_by_key(|(_, w)| w.last_used)
                .map(|(k, _)| k.clone());
            if let Some(victim) = victim {
                self.windows.remove(&victim);
            }
        }
        let window = self
            .windows
            .entry(key.clone())
            .or_insert_with(|| Window::new(now));
        window.last_used = now;
        window.record(
            seq,
            Answered {
                command,
                reply,
                at: now,
            },
        );
    }

    /// Number of sessions whose windows are kept.
    pub fn sessions(&self) -> usize {
        self.windows.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::operator_to_edge::{Action, Outcome, RejectReason};

    fn command() -> Command {
        Command {
            operator: OperatorId::new("anna").unwrap(),
            control_token: None,
            action: Action::Hold,
        }
    }

    fn entry(seq: u64, at: Instant) -> Answered {
        Answered {
            command: command(),
            reply: reply(seq),
            at,
        }
    }

    fn reply(seq: u64) -> CommandReply {
        CommandReply {
            operator: None,
            command_epoch: SessionEpoch(1),
            command_seq: seq,
            outcome: Outcome::Rejected {
                reason: RejectReason::Busy,
            },
        }
    }

    fn key(name: &str) -> SessionKey {
        (OperatorId::new(name).unwrap(), SessionEpoch(7))
    }

    #[test]
    fn window_accepts_each_number_once_and_refuses_below_the_window() {
        let now = Instant::now();
        let mut g = ReplayGuard::new(8);
        let k = key("anna");
        for seq in [5, 3, 100, 37, 99] {
            assert_eq!(g.check(&k, seq), SeqCheck::Fresh, "seq {seq}");
            g.record(&k, seq, command(), reply(seq), now, None);
            assert_eq!(g.check(&k, seq), SeqCheck::Replayed(Some(entry(seq, now))));
        }
        // 37 is exactly 63 behind 100: still in the window; 36 is not.
        assert_eq!(g.check(&k, 37), SeqCheck::Replayed(Some(entry(37, now))));
        assert_eq!(g.check(&k, 36), SeqCheck::OutOfOrder { newest_seq: 100 });
        assert_eq!(g.check(&k, 3), SeqCheck::OutOfOrder { newest_seq: 100 });
        assert_eq!(g.check(&k, 50), SeqCheck::Fresh);
        // A jump of more than the window clears it.
        g.record(&k, 1000, command(), reply(1000), now, None);
        assert_eq!(g.check(&k, 999), SeqCheck::Fresh);
        assert_eq!(g.check(&k, 100), SeqCheck::OutOfOrder { newest_seq: 1000 });
    }

    #[test]
    fn sessions_are_bounded_and_the_pinned_one_survives() {
        let t0 = Instant::now();
        let mut g = ReplayGuard::new(2);
        let pinned = key("boss");
        g.record(&pinned, 1, command(), reply(1), t0, Some(&pinned));
        for (i, name) in ["a", "b", "c", "d"].iter().enumerate() {
            let now = t0 + std::time::Duration::from_millis(i as u64 + 1);
            g.record(&key(name), 1, command(), reply(1), now, Some(&pinned));
        }
        assert_eq!(g.sessions(), 2);
        assert_eq!(g.check(&pinned, 1), SeqCheck::Replayed(Some(entry(1, t0))));
        let d_at = t0 + std::time::Duration::from_millis(4);
        assert_eq!(
            g.check(&key("d"), 1),
            SeqCheck::Replayed(Some(entry(1, d_at)))
        );
    }
}
