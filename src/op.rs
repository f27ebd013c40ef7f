//! `cairn op`: an operator's command to the site, on `operator/command`. An e-stop waits for the
//! machine to confirm it and says so; an unconfirmed e-stop is an error, so that a script or a
//! person never takes silence for a stopped machine.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use cairn_fabric::probe;
use cairn_mission::operator::{ACK_CODE, REFUSED_CODE, ack_subject};
use cairn_protocol::messages::{Alert, OperatorAction, OperatorCommand};
use cairn_protocol::{Id, SiteKeys, Stamped, decode, encode};
use cairn_site_config::SiteConfig;

/// What an operator can ask, as `cairn op` spells it.
#[derive(clap::Subcommand, Clone, Debug)]
pub enum OpAction {
    /// Stop all motion now; waits for the machine to confirm.
    Estop,
    /// Clear an e-stop; motion resumes only on new commands.
    ClearEstop,
    /// Pause the mission after the current motion.
    Pause,
    /// Resume a paused mission.
    Resume,
    /// Abort the mission: the machine halts and the sequencer stops.
    Abort,
    /// Take the planner's N-th alternative (0 = its best) for the next stone.
    Choose { alternative: u32 },
    /// Go ahead with the proposed flip and regrasp.
    ConfirmFlip,
    /// Start the mission (`cairn serve mission` waits for it unless `[mission] autostart`).
    Start,
}

impl OpAction {
    fn action(&self) -> OperatorAction {
        match *self {
            OpAction::Estop => OperatorAction::EStop,
            OpAction::ClearEstop => OperatorAction::ClearEStop,
            OpAction::Pause => OperatorAction::Pause,
            OpAction::Resume => OperatorAction::Resume,
            OpAction::Abort => OperatorAction::Abort,
            OpAction::Choose { alternative } => OperatorAction::Choose { alternative },
            OpAction::ConfirmFlip => OperatorAction::ConfirmFlip,
            OpAction::Start => OperatorAction::Start,
        }
    }
}

/// Resolves true once a subscriber matches `publisher` (false if its status cannot be had).
async fn matched(publisher: &zenoh::pubsub::Publisher<'_>) -> bool {
    // The listener first, so that a match between the look and the listening is not missed.
    let Ok(listener) = publisher.matching_listener().await else {
        return false;
    };
    if publisher.matching_status().await.is_ok_and(|s| s.matching()) {
        return true;
    }
    while let Ok(status) = listener.recv_async().await {
        if status.matching() {
            return true;
        }
    }
    false
}

/// Who is at the console: `$USER@host`, or `operator`.
fn default_operator() -> String {
    let user = std::env::var("USER").unwrap_or_else(|_| "operator".into());
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    match host.trim() {
        "" => user,
        host => format!("{user}@{host}"),
    }
}

/// The first alert on `alerts` that `wanted` picks within `timeout`; undecodable ones are
/// skipped.
async fn first_alert(
    alerts: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    timeout: Duration,
    wanted: impl Fn(&Alert) -> bool,
) -> Option<Alert> {
    tokio::time::timeout(timeout, async {
        while let Ok(sample) = alerts.recv_async().await {
            if let Ok(alert) = decode::<Alert>(&sample.payload().to_bytes())
                && wanted(&alert.body)
            {
                return Some(alert.body);
            }
        }
        None
    })
    .await
    .ok()
    .flatten()
}

pub async fn run(
    site: &SiteConfig,
    machine: &Id,
    action: &OpAction,
    operator: Option<String>,
    reason: String,
    timeout: Duration,
) -> Result<()> {
    let keys = SiteKeys::new(site.site_id().clone());
    let session = probe::open_observer(site, machine).await?;
    // Only the sequencer acts on all but the e-stop's two, and the machine listens too: a
    // publisher matched by the machine alone would send a start that no mission hears.
    let for_mission = !matches!(action, OpAction::Estop | OpAction::ClearEstop);
    if for_mission {
        let alive = probe::alive_now(&session, &keys, timeout).await?;
        if !alive
            .iter()
            .any(|(service, _)| *service == cairn_protocol::ServiceName::Mission)
        {
            session.close().await.ok();
            bail!(
                "no mission is up on site {} (`cairn serve mission`, or `cairn up`): the command was not sent",
                keys.site()
            );
        }
    }
    let command = OperatorCommand {
        action: action.action(),
        operator: operator.unwrap_or_else(default_operator),
        reason,
    };
    // Listen for the machine's answer (an e-stop's) or the mission's acknowledgement (the
    // rest) before asking, so that a fast answer is not missed (zenoh's default handler is a
    // bounded queue).
    let answering = if for_mission {
        keys.mission_alert()
    } else {
        keys.machine_alert()
    };
    let alerts = session
        .declare_subscriber(&answering)
        .await
        .map_err(|e| anyhow::anyhow!("cannot subscribe to {answering}: {e}"))?;
    let stamp_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let bytes = encode(&Stamped::new(0, stamp_ns, "", "operator", command.clone()))?;
    let publisher = session
        .declare_publisher(keys.operator_command())
        .await
        .map_err(|e| anyhow::anyhow!("cannot publish on {}: {e}", keys.operator_command()))?;
    // A session just opened may not yet know who listens, and zenoh drops a put that matches
    // no subscriber it knows of: wait until the machine or the sequencer is matched.
    if !tokio::time::timeout(timeout, matched(&publisher))
        .await
        .unwrap_or(false)
    {
        session.close().await.ok();
        bail!(
            "nothing listens on {} (no machine, no sequencer) within {} ms: the command was not sent",
            keys.operator_command(),
            timeout.as_millis()
        );
    }
    publisher
        .put(bytes)
        .await
        .map_err(|e| anyhow::anyhow!("cannot send the command: {e}"))?;
    let confirmed = match command.action {
        OperatorAction::EStop => Some("estop"),
        OperatorAction::ClearEStop => Some("estop_cleared"),
        _ => None,
    };
    let Some(code) = confirmed else {
        // The mission acknowledges what it took: a token left by a mission just killed
        // passes the liveliness check above, but takes nothing.
        let subject = ack_subject(stamp_ns);
        let answer = first_alert(&alerts, timeout, |a| {
            (a.code == ACK_CODE || a.code == REFUSED_CODE) && a.subject.as_deref() == Some(subject.as_str())
        })
        .await;
        session.close().await.ok();
        if let Some(refused) = answer.as_ref().filter(|a| a.code == REFUSED_CODE) {
            bail!("the mission did not take it: {}", refused.message);
        }
        if answer.is_none() {
            bail!(
                "{:?} was sent, but no mission acknowledged it within {} ms: it may not have been taken (`cairn status` says whether a mission is up)",
                command.action,
                timeout.as_millis()
            );
        }
        println!("mission took {:?} from {}", command.action, command.operator);
        return Ok(());
    };
    let answer = first_alert(&alerts, timeout, |a| a.code == code).await;
    session.close().await.ok();
    let outcome: Result<()> = match answer {
        Some(alert) => {
            println!("machine confirmed: {}", alert.message);
            Ok(())
        }
        // Clearing an e-stop that was not set gets no answer: say so rather than fail.
        _ if code == "estop_cleared" => {
            println!("sent; the machine did not answer (it was not e-stopped, or is not running)");
            Ok(())
        }
        _ => bail!(
            "the e-stop was sent, but the machine did not confirm it within {} ms: check the machine directly",
            timeout.as_millis()
        ),
    };
    outcome.context("cairn op")
}
