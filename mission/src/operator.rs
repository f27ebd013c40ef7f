//! The operator's commands as the sequencer takes them, from `operator/command` (`cairn op`):
//! pause and resume, abort, the planner's N-th alternative for the next stone, and the
//! confirmation of a proposed flip. E-stops are the machine's own business (it halts at once
//! and says so, which ends any motion running); the sequencer only notes them.
//!
//! The desk holds the latest of each, not a queue: a burst of commands cannot grow it. What the
//! operator sent is kept for the journal in a short log (the oldest dropped and counted).

use std::collections::VecDeque;
use std::time::Duration;

use cairn_fabric::{Node, NodeError};
use cairn_protocol::messages::{Alert, OperatorAction, OperatorCommand, Severity};
use tokio::sync::watch;

/// Commands kept for the journal between two looks by the sequencer.
const LOG_KEPT: usize = 64;

/// What the operator has asked, as it stands.
#[derive(Debug, Clone, Default)]
pub struct Desk {
    /// The pause in force (who and why), until a resume.
    pub paused: Option<OperatorCommand>,
    /// The abort, once sent: it stands for the rest of the run.
    pub aborted: Option<OperatorCommand>,
    /// The alternative chosen for the next stone (0 is the planner's best), until taken.
    pub chosen: Option<u32>,
    /// Flip confirmations received so far: a proposal counts those after it.
    pub flips_confirmed: u64,
    /// The start, once sent.
    pub started: Option<OperatorCommand>,
    /// The commands received and not yet journalled, oldest first.
    pub log: VecDeque<OperatorCommand>,
    /// Commands dropped from a full log.
    pub log_dropped: u64,
    /// Set once the mission has stopped, saying how: a command after that is refused (there is
    /// nothing left to pause or abort), not acknowledged as taken.
    pub closed: Option<String>,
}

impl Desk {
    fn take(&mut self, command: OperatorCommand) {
        match command.action {
            OperatorAction::Pause => self.paused = Some(command.clone()),
            OperatorAction::Resume => self.paused = None,
            OperatorAction::Abort => self.aborted = Some(command.clone()),
            OperatorAction::Choose { alternative } => self.chosen = Some(alternative),
            OperatorAction::ConfirmFlip => self.flips_confirmed += 1,
            OperatorAction::Start => self.started = Some(command.clone()),
            OperatorAction::EStop | OperatorAction::ClearEStop => {}
        }
        if self.log.len() >= LOG_KEPT {
            self.log.pop_front();
            self.log_dropped += 1;
        }
        self.log.push_back(command);
    }
}

/// Who asked and why, for a message: `"ann (wind)"`.
pub fn by(command: &OperatorCommand) -> String {
    match command.reason.trim() {
        "" => command.operator.clone(),
        reason => format!("{} ({reason})", command.operator),
    }
}

/// Acknowledgements waiting to be published, at most.
const ACKS_QUEUED: usize = 64;

/// The alert code of a command's acknowledgement on `mission/alert`.
pub const ACK_CODE: &str = "operator_command";

/// The subject that names a command by its stamp, in its acknowledgement.
pub fn ack_subject(stamp_ns: u64) -> String {
    format!("operator command {stamp_ns}")
}

/// The alert code of a command's refusal on `mission/alert`, its subject as the
/// acknowledgement's: the mission has stopped and takes no more commands.
pub const REFUSED_CODE: &str = "operator_command_refused";

/// The refusal of `command`, sent at `stamp_ns`, by a mission that `why` (has stopped).
fn refusal(stamp_ns: u64, command: &OperatorCommand, why: &str) -> Alert {
    Alert {
        severity: Severity::Warning,
        code: REFUSED_CODE.to_string(),
        message: format!("{:?} by {}: not taken, {why}", command.action, by(command)),
        subject: Some(ack_subject(stamp_ns)),
    }
}

/// The acknowledgement of `command`, sent at `stamp_ns`.
fn acknowledgement(stamp_ns: u64, command: &OperatorCommand) -> Alert {
    Alert {
        severity: Severity::Info,
        code: ACK_CODE.to_string(),
        message: format!("{:?} by {}: taken", command.action, by(command)),
        subject: Some(ack_subject(stamp_ns)),
    }
}

/// How a wait on the operator ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Waited {
    /// What was waited for came.
    Done,
    /// The operator aborted: by whom.
    Aborted(String),
    /// Nothing came within the deadline.
    TimedOut,
}

/// The operator's desk, shared by whoever acts on it (the sequencer, its machine link).
#[derive(Clone)]
pub struct Console {
    tx: watch::Sender<Desk>,
}

impl Console {
    /// Subscribes to `operator/command`; a malformed command is counted and dropped by the node.
    /// Each command taken is acknowledged on `mission/alert` (`operator_command`, its subject
    /// `operator command <stamp_ns>`), so that `cairn op` knows a mission, not a stale token,
    /// took it; once `close`d, each is refused there instead (`operator_command_refused`).
    pub async fn subscribe(node: &Node) -> Result<Console, NodeError> {
        let console = Console::detached();
        let tx = console.tx.clone();
        let (ack_tx, mut acks) = tokio::sync::mpsc::channel::<Alert>(ACKS_QUEUED);
        let publisher = node.clone();
        tokio::spawn(async move {
            while let Some(ack) = acks.recv().await {
                if let Err(e) = publisher.put(&publisher.keys().mission_alert(), "", ack).await {
                    tracing::warn!("an operator command not acknowledged: {e}");
                }
            }
        });
        node.subscribe::<OperatorCommand, _>(&node.keys().operator_command(), move |command| {
            tracing::info!(action = ?command.body.action, "operator: {}", by(&command.body));
            let closed = tx.borrow().closed.clone();
            let ack = match closed {
                Some(why) => refusal(command.stamp_ns, &command.body, &why),
                None => {
                    let ack = acknowledgement(command.stamp_ns, &command.body);
                    tx.send_modify(|desk| desk.take(command.body));
                    ack
                }
            };
            // A full queue loses the acknowledgement, not the command.
            let _ = ack_tx.try_send(ack);
        })
        .await?;
        Ok(console)
    }

    /// A console no command reaches but `take` (for tests and tools).
    pub fn detached() -> Console {
        Console {
            tx: watch::Sender::new(Desk::default()),
        }
    }

    /// Takes `command` as if it had come over the network.
    pub fn take(&self, command: OperatorCommand) {
        self.tx.send_modify(|desk| desk.take(command));
    }

    /// Takes no more commands: the mission has stopped (`why` says how, for the refusals).
    pub fn close(&self, why: impl Into<String>) {
        let why = why.into();
        self.tx.send_modify(|desk| desk.closed = Some(why));
    }

    /// The desk now.
    pub fn now(&self) -> Desk {
        self.tx.borrow().clone()
    }

    /// The commands received since the last call, oldest first, with how many were dropped.
    pub fn drain_log(&self) -> (Vec<OperatorCommand>, u64) {
        let mut taken = (Vec::new(), 0);
        self.tx.send_modify(|desk| {
            taken = (desk.log.drain(..).collect(), std::mem::take(&mut desk.log_dropped));
        });
        taken
    }

    /// The alternative chosen for the next stone, taken (it applies once).
    pub fn take_choice(&self) -> Option<u32> {
        let mut chosen = None;
        self.tx.send_modify(|desk| chosen = desk.chosen.take());
        chosen
    }

    /// Waits while paused, at most `limit`: `Done` once resumed (at once if not paused).
    pub async fn while_paused(&self, limit: Duration) -> Waited {
        self.wait_for(limit, |desk| desk.paused.is_none()).await
    }

    /// The flip confirmations received so far: a proposal made now waits for one more.
    pub fn flips_confirmed(&self) -> u64 {
        self.tx.borrow().flips_confirmed
    }

    /// Waits, at most `limit`, for a flip confirmation after the `seen`-th (`flips_confirmed`
    /// when the flip was proposed): one sent before the proposal does not confirm it.
    pub async fn flip_confirmation(&self, seen: u64, limit: Duration) -> Waited {
        self.wait_for(limit, |desk| desk.flips_confirmed > seen).await
    }

    /// Resolves once the operator starts the mission (at once if the start came already);
    /// an abort before it says not to start: by whom. No deadline: the operator's to give.
    pub async fn started(&self) -> Result<(), String> {
        let mut desk = self.tx.subscribe();
        loop {
            {
                let now = desk.borrow_and_update();
                if let Some(command) = &now.aborted {
                    return Err(by(command));
                }
                if now.started.is_some() {
                    return Ok(());
                }
            }
            // The sender lives in `self`: `changed` cannot fail while this waits.
            if desk.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }

    /// Resolves once the operator aborts, with by whom.
    pub async fn aborted(&self) -> String {
        let mut desk = self.tx.subscribe();
        loop {
            if let Some(command) = &desk.borrow_and_update().aborted {
                return by(command);
            }
            // The sender lives in `self`: `changed` cannot fail while this waits.
            if desk.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }

    async fn wait_for(&self, limit: Duration, done: impl Fn(&Desk) -> bool) -> Waited {
        let mut desk = self.tx.subscribe();
        let waiting = async {
            loop {
                {
                    let now = desk.borrow_and_update();
                    if let Some(command) = &now.aborted {
                        return Waited::Aborted(by(command));
                    }
                    if done(&now) {
                        return Waited::Done;
                    }
                }
                if desk.changed().await.is_err() {
                    std::future::pending::<()>().await;
                }
            }
        };
        tokio::time::timeout(limit, waiting).await.unwrap_or(Waited::TimedOut)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(action: OperatorAction) -> OperatorCommand {
        OperatorCommand {
            action,
            operator: "ann".into(),
            reason: "test".into(),
        }
    }

    #[tokio::test]
    async fn a_pause_holds_until_resumed_and_an_abort_ends_any_wait() {
        let console = Console::detached();
        assert_eq!(console.while_paused(Duration::from_millis(10)).await, Waited::Done);
        console.take(command(OperatorAction::Pause));
        assert_eq!(console.while_paused(Duration::from_millis(20)).await, Waited::TimedOut);
        let waiting = console.clone();
        let resumed = tokio::spawn(async move { waiting.while_paused(Duration::from_secs(5)).await });
        console.take(command(OperatorAction::Resume));
        assert_eq!(resumed.await.ok(), Some(Waited::Done));
        console.take(command(OperatorAction::Pause));
        console.take(command(OperatorAction::Abort));
        assert_eq!(
            console.while_paused(Duration::from_secs(5)).await,
            Waited::Aborted("ann (test)".into())
        );
        assert_eq!(
            tokio::time::timeout(Duration::from_secs(1), console.aborted())
                .await
                .ok(),
            Some("ann (test)".to_string())
        );
    }

    #[tokio::test]
    async fn a_choice_applies_once_and_a_flip_needs_a_fresh_confirmation() {
        let console = Console::detached();
        assert_eq!(console.take_choice(), None);
        console.take(command(OperatorAction::Choose { alternative: 2 }));
        console.take(command(OperatorAction::Choose { alternative: 3 }));
        assert_eq!(console.take_choice(), Some(3));
        assert_eq!(console.take_choice(), None);
        // Confirmed before it was proposed: not a confirmation of this flip.
        console.take(command(OperatorAction::ConfirmFlip));
        let proposed = console.flips_confirmed();
        assert_eq!(
            console.flip_confirmation(proposed, Duration::from_millis(20)).await,
            Waited::TimedOut
        );
        let waiting = console.clone();
        let confirmed = tokio::spawn(async move { waiting.flip_confirmation(proposed, Duration::from_secs(5)).await });
        console.take(command(OperatorAction::ConfirmFlip));
        assert_eq!(confirmed.await.ok(), Some(Waited::Done));
    }

    #[test]
    fn the_log_keeps_the_newest_and_counts_what_it_dropped() {
        let console = Console::detached();
        for n in 0..(LOG_KEPT as u32 + 3) {
            console.take(command(OperatorAction::Choose { alternative: n }));
        }
        let (log, dropped) = console.drain_log();
        assert_eq!((log.len(), dropped), (LOG_KEPT, 3));
        assert_eq!(log[0].action, OperatorAction::Choose { alternative: 3 });
        assert_eq!(console.drain_log(), (Vec::new(), 0));
    }
}
