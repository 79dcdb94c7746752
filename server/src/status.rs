//! Why a call is refused, and the one place a refusal becomes a gRPC status: every module
//! of the service returns a [`Refusal`]; [`From<Refusal> for Status`] picks the code.

use stance_env::Error;
use tonic::Status;

/// Why a call was refused: the service's one error type.
#[derive(Clone, Debug, PartialEq)]
pub enum Refusal {
    /// A request field, named by its path in the proto request (`config.mechanics.body_mass`,
    /// `actions`, `seed, seeds` for two in conflict), is malformed or out of range.
    BadField {
        /// The proto path.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The call is over one of this server's limits (the message says which flag).
    OverLimit(String),
    /// No open batch has the id.
    NoBatch(String),
    /// An environment must be reset before it steps.
    NeedsReset {
        /// Its index in the batch.
        index: usize,
    },
    /// The call was cancelled (by the client, its deadline or the server's timeout) and
    /// changed nothing.
    Cancelled,
    /// A request message did not arrive in time (the message says which limit). Not
    /// CANCELLED: tonic reads a request body's CANCELLED as the client's ending it.
    Stalled(String),
    /// The call lacks this server's token.
    Unauthenticated(String),
    /// The server failed (a bug, or the operating system): nothing the client can change.
    Internal(String),
}

impl Refusal {
    /// A bad request field.
    pub fn field(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Refusal::BadField {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl From<Refusal> for Status {
    fn from(refusal: Refusal) -> Status {
        match refusal {
            Refusal::BadField { field, reason } => {
                Status::invalid_argument(format!("{field}: {reason}"))
            }
            Refusal::OverLimit(why) => Status::resource_exhausted(why),
            Refusal::NoBatch(why) => Status::not_found(why),
            Refusal::NeedsReset { index } => Status::failed_precondition(format!(
                "environment {index} must be reset before it steps (call Reset, with a mask for just the ended ones)"
            )),
            Refusal::Cancelled => Status::cancelled(Error::Cancelled.to_string()),
            Refusal::Stalled(why) => Status::deadline_exceeded(why),
            Refusal::Unauthenticated(why) => Status::unauthenticated(why),
            Refusal::Internal(why) => {
                // A refusal no valid input should reach: kept in the log for the report.
                tracing::error!(reason = %why, "answered INTERNAL");
                Status::internal(why)
            }
        }
    }
}

/// A `stance-env` error about a request's inputs: the library names them as the proto does
/// (`actions`, `commands[0].height`, `env_index`, `mask`, `seeds`). Errors about a
/// configuration never come this way: [`crate::convert`] maps those while decoding, to
/// the proto path of the field they came from.
impl From<Error> for Refusal {
    fn from(error: Error) -> Refusal {
        match error {
            Error::NeedsReset { index } => Refusal::NeedsReset { index },
            Error::InvalidParameter { field, reason } => Refusal::BadField { field, reason },
            Error::Shape {
                field,
                got,
                expected,
            } => Refusal::field(field, format!("has {got} entries, expected {expected}")),
            Error::NotFinite {
                field,
                index,
                value,
            } => Refusal::field(
                format!("{field}[{index}]"),
                format!("is not finite ({value})"),
            ),
            Error::Snapshot(why) => Refusal::field("state", why),
            Error::Cancelled => Refusal::Cancelled,
        }
    }
}

/// Most characters of a client's input an error message repeats.
pub const ECHO_CHARS: usize = 100;

/// `input` quoted for an error message, cut to [`ECHO_CHARS`] characters (with the total
/// length said when cut), so that no error is larger than its cause warrants.
pub fn echo(input: &str) -> String {
    let count = input.chars().count();
    if count <= ECHO_CHARS {
        format!("{input:?}")
    } else {
        let head: String = input.chars().take(ECHO_CHARS).collect();
        format!("{head:?}... ({count} characters)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_get_their_codes_and_name_the_field() {
        let status = Status::from(Refusal::from(Error::InvalidParameter {
            field: "commands[0].height".into(),
            reason: "must be > 0".into(),
        }));
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert_eq!(status.message(), "commands[0].height: must be > 0");
        let needs = Status::from(Refusal::from(Error::NeedsReset { index: 3 }));
        assert_eq!(needs.code(), tonic::Code::FailedPrecondition);
        let cancelled = Status::from(Refusal::from(Error::Cancelled));
        assert_eq!(cancelled.code(), tonic::Code::Cancelled);
        let shape = Status::from(Refusal::from(Error::Shape {
            field: "mask".into(),
            got: 2,
            expected: 3,
        }));
        assert_eq!(shape.message(), "mask: has 2 entries, expected 3");
        assert_eq!(
            Status::from(Refusal::OverLimit("x".into())).code(),
            tonic::Code::ResourceExhausted
        );
    }

    #[test]
    fn echoes_are_short() {
        assert_eq!(echo("batch"), "\"batch\"");
        let long = "x".repeat(1 << 20);
        assert!(echo(&long).len() < ECHO_CHARS + 40, "{}", echo(&long).len());
    }
}
