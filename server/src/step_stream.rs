//! `StepStream`: unary `Step` over one long-lived bidirectional stream.
//!
//! A unary call costs its setup (headers, a new HTTP/2 stream, a status) on both sides for
//! every step; for one environment that is more than its physics. On a stream each step is
//! one message each way. Every request is answered by the unary handler itself, so the
//! answers, validation and status codes are `Step`'s by construction.
//!
//! The responses are produced as the client's body is read, on the connection's task: no
//! extra task or channel between the two, and when the client goes the pending step's
//! future is dropped (a step on the pool then stops, changing nothing, as a cancelled
//! `Step` does).

use std::pin::Pin;

use futures_util::Stream;
use futures_util::stream::{self, StreamExt};
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_server::StanceService as Stance;
use tonic::{Request, Status, Streaming};

use crate::inflight::Gate;
use crate::service::StanceService;

/// The responses of one `StepStream` call.
pub type Responses = Pin<Box<dyn Stream<Item = Result<pb::StepStreamResponse, Status>> + Send>>;

/// Answers each request of `inbound` in turn with what `Step` answers; the first refused
/// request ends the stream with its status (the client's closing its side ends it cleanly).
///
/// Each step is the stream's call's as to the budget (`gate`): refused while the client's
/// unread answers fill its share, as a unary `Step` is ([`crate::inflight`]).
pub fn responses(
    service: StanceService,
    inbound: Streaming<pb::StepStreamRequest>,
    gate: Option<Gate>,
) -> Responses {
    let answers = stream::unfold(Some((service, inbound, gate)), |state| async move {
        let (service, mut inbound, gate) = state?;
        let request = match inbound.next().await? {
            Ok(request) => request,
            Err(status) => return Some((Err(status), None)),
        };
        let step = pb::StepRequest {
            batch_id: request.batch_id,
            actions: request.actions,
        };
        let mut step = Request::new(step);
        if let Some(gate) = &gate {
            step.extensions_mut().insert(gate.clone());
        }
        match Stance::step(&service, step).await {
            Ok(answer) => {
                let answer = pb::StepStreamResponse {
                    result: answer.into_inner().result,
                };
                Some((Ok(answer), Some((service, inbound, gate))))
            }
            Err(status) => Some((Err(status), None)),
        }
    });
    Box::pin(answers)
}
