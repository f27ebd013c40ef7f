//! Calling another service's rpc over zenoh, with a deadline: its reply, or its typed refusal.

use std::time::Duration;

use cairn_fabric::Node;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{RpcCode, RpcError};
use cairn_protocol::{Message, ServiceName, Stamped, decode, encode};

#[derive(Debug, thiserror::Error)]
pub enum CallError {
    /// The service answered with a refusal: act on its `code`.
    #[error("{service} refused {method}: {} ({})", .refusal.message, .refusal.code.as_str())]
    Refused {
        service: ServiceName,
        method: String,
        refusal: RpcError,
    },
    #[error("no answer from {service} to {method} within {timeout:?}: {detail}")]
    NoAnswer {
        service: ServiceName,
        method: String,
        timeout: Duration,
        detail: String,
    },
    #[error("{service}'s answer to {method} is unusable: {detail}")]
    Malformed {
        service: ServiceName,
        method: String,
        detail: String,
    },
}

impl CallError {
    /// The refusal's code, or `None` when the service did not answer usably.
    pub fn code(&self) -> Option<&RpcCode> {
        match self {
            CallError::Refused { refusal, .. } => Some(&refusal.code),
            _ => None,
        }
    }
}

/// Asks `service`'s `method` with `body`; waits at most `timeout`.
pub async fn call<Q: Message, R: Message>(
    node: &Node,
    service: ServiceName,
    method: RpcMethod,
    body: Q,
    timeout: Duration,
) -> Result<Stamped<R>, CallError> {
    let key = node.keys().rpc(service, method);
    let method = key.rsplit('/').next().unwrap_or_default().to_string();
    let no_answer = |detail: String| CallError::NoAnswer {
        service,
        method: method.clone(),
        timeout,
        detail,
    };
    let malformed = |detail: String| CallError::Malformed {
        service,
        method: method.clone(),
        detail,
    };
    let payload = encode(&Stamped::new(0, node.now_ns(), "", node.service().as_str(), body))
        .map_err(|e| malformed(format!("the request does not encode: {e}")))?;
    let replies = node
        .session()
        .get(&key)
        .payload(payload)
        .timeout(timeout)
        .await
        .map_err(|e| no_answer(e.to_string()))?;
    let reply = tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async())
        .await
        .map_err(|_| no_answer("the reply channel stayed silent".into()))?
        .map_err(|e| no_answer(e.to_string()))?;
    match reply.result() {
        Ok(sample) => decode::<R>(&sample.payload().to_bytes()).map_err(|e| malformed(e.to_string())),
        Err(e) => match decode::<RpcError>(&e.payload().to_bytes()) {
            Ok(refusal) => Err(CallError::Refused {
                service,
                method: method.clone(),
                refusal: refusal.body,
            }),
            // zenoh's own (its query timed out: "Timeout"), in text, or a reply we cannot read.
            Err(decode_error) => {
                let bytes = e.payload().to_bytes();
                Err(no_answer(match std::str::from_utf8(&bytes) {
                    Ok(text) if !text.is_empty() && text.len() <= 200 => format!("zenoh replied {text:?}"),
                    _ => format!("an error that is not an RpcError: {decode_error}"),
                }))
            }
        },
    }
}
