//! The `Stamped<T>` envelope and its CBOR codec.
//!
//! Decoding reads the schema first and refuses a payload of another type before it looks at the
//! body; it refuses trailing bytes, truncated input and garbage with a typed error, and never
//! panics (the property tests feed it random bytes, truncations and bit flips).

use cbor4ii::core::dec::{Read as _, Reference};
use cbor4ii::core::utils::SliceReader;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A message body type with its wire schema, `"cairn.<Type>/<major>"`.
///
/// Within a major version only add fields, each `#[serde(default)]`; a breaking change bumps
/// the major, and old readers then refuse the payload by schema rather than misread it.
pub trait Message: Serialize + DeserializeOwned {
    const SCHEMA: &'static str;
}

/// Every payload on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stamped<T> {
    /// `"cairn.<Type>/<major>"`, checked before the body is decoded.
    pub schema: String,
    /// Per-publisher sequence number, to spot drops and reordering.
    pub seq: u64,
    /// Site-clock time of the data (not of sending), in nanoseconds.
    pub stamp_ns: u64,
    /// The frame the body's geometry is expressed in (`world`, `cabin`, `lidar_left`, ...).
    pub frame: String,
    /// Who published it: `<service>@<machine>`.
    pub source: String,
    pub body: T,
}

impl<T: Message> Stamped<T> {
    pub fn new(seq: u64, stamp_ns: u64, frame: impl Into<String>, source: impl Into<String>, body: T) -> Self {
        Self {
            schema: T::SCHEMA.to_string(),
            seq,
            stamp_ns,
            frame: frame.into(),
            source: source.into(),
            body,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("cannot encode {schema}: {detail}")]
    Cbor { schema: &'static str, detail: String },
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("empty payload")]
    Empty,
    #[error("payload is not a cairn envelope: {detail}")]
    NotAnEnvelope { detail: String },
    #[error("schema mismatch: expected {expected}, found {found:?}")]
    SchemaMismatch { expected: &'static str, found: String },
    #[error("{schema} payload is truncated: {detail}")]
    Truncated { schema: &'static str, detail: String },
    #[error("{schema} payload has {count} trailing bytes after the envelope")]
    TrailingBytes { schema: &'static str, count: usize },
    #[error("{schema} payload is malformed: {detail}")]
    Malformed { schema: &'static str, detail: String },
    /// Well-formed, but its content is unusable (set by the receiving service).
    #[error("{schema} message is invalid: {detail}")]
    Invalid { schema: &'static str, detail: String },
}

/// Encodes a stamped message. The schema written is always `T::SCHEMA`, whatever `msg.schema`
/// holds, so a sender cannot mislabel its payload.
pub fn encode<T: Message>(msg: &Stamped<T>) -> Result<Vec<u8>, EncodeError> {
    let wire = StampedRef {
        schema: T::SCHEMA,
        seq: msg.seq,
        stamp_ns: msg.stamp_ns,
        frame: &msg.frame,
        source: &msg.source,
        body: &msg.body,
    };
    cbor4ii::serde::to_vec(Vec::new(), &wire).map_err(|e| EncodeError::Cbor {
        schema: T::SCHEMA,
        detail: e.to_string(),
    })
}

/// Decodes a stamped message of type `T`, checking the schema first.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<Stamped<T>, DecodeError> {
    let found = peek_schema(bytes)?;
    if found != T::SCHEMA {
        return Err(DecodeError::SchemaMismatch {
            expected: T::SCHEMA,
            found,
        });
    }
    let mut de = cbor4ii::serde::Deserializer::new(SliceReader::new(bytes));
    let msg = Stamped::<T>::deserialize(&mut de).map_err(|e| classify(T::SCHEMA, e))?;
    let mut rest = de.into_inner();
    let count = match rest.fill(usize::MAX) {
        Ok(Reference::Long(left) | Reference::Short(left)) => left.len(),
        Err(never) => match never {},
    };
    if count > 0 {
        return Err(DecodeError::TrailingBytes {
            schema: T::SCHEMA,
            count,
        });
    }
    Ok(msg)
}

/// The schema of a payload, without decoding its body: lets a generic consumer (the viewer)
/// dispatch on type.
pub fn peek_schema(bytes: &[u8]) -> Result<String, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    // Unknown fields (the body among them) are skipped, so this reads only the header.
    let header: Header = cbor4ii::serde::from_slice(bytes).map_err(|e| match classify("envelope", e) {
        truncated @ DecodeError::Truncated { .. } => truncated,
        other => DecodeError::NotAnEnvelope {
            detail: other.to_string(),
        },
    })?;
    Ok(header.schema)
}

#[derive(Deserialize)]
struct Header {
    schema: String,
}

#[derive(Serialize)]
struct StampedRef<'a, T> {
    schema: &'static str,
    seq: u64,
    stamp_ns: u64,
    frame: &'a str,
    source: &'a str,
    body: &'a T,
}

fn classify(schema: &'static str, e: cbor4ii::serde::DecodeError<std::convert::Infallible>) -> DecodeError {
    use cbor4ii::core::error::DecodeError as Core;
    match &e {
        cbor4ii::serde::DecodeError::Core(Core::Eof { .. }) => DecodeError::Truncated {
            schema,
            detail: e.to_string(),
        },
        _ => DecodeError::Malformed {
            schema,
            detail: e.to_string(),
        },
    }
}
