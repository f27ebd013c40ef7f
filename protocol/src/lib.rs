//! cairn's wire protocol: key expressions, the `Stamped<T>` envelope, the CBOR codec and the
//! message types. No I/O and no zenoh session logic live here, so every service (and any foreign
//! machine driver) can share one definition of what crosses the wire.

pub mod blob;
pub mod codec;
pub mod grasp_plan;
pub mod keys;
pub mod messages;
pub mod wall_plan;

pub use blob::{BlobError, F32Blob, F32x3Blob, U8Blob, U32x3Blob};
pub use codec::{DecodeError, EncodeError, Message, Stamped, decode, encode, peek_schema};
pub use keys::{Id, KeyError, ServiceName, SiteKeys};

/// The protocol's own version, reported by every node in its `ping` reply and by `cairn status`.
/// It changes when any schema's major version changes.
pub const PROTOCOL_VERSION: u32 = 1;

#[cfg(test)]
mod wire_tests;
