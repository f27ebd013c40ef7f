//! Bulk data as little-endian byte blobs (`serde_bytes`), not CBOR arrays of numbers: a 60k-point
//! cloud is one 720 kB byte string that encodes and decodes at memory speed.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BlobError {
    #[error("{what}: {len} bytes is not a whole number of {stride}-byte elements")]
    Ragged {
        what: &'static str,
        len: usize,
        stride: usize,
    },
    #[error("{what}: {found} elements where {expected} were expected")]
    CountMismatch {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("{what}: index {index} at triangle {triangle} is out of range for {vertices} vertices")]
    IndexOutOfRange {
        what: &'static str,
        triangle: usize,
        index: u32,
        vertices: usize,
    },
}

macro_rules! triple_blob {
    ($(#[$doc:meta])* $name:ident, $scalar:ty) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
        #[cfg_attr(test, derive(proptest_derive::Arbitrary))]
        #[serde(transparent)]
        pub struct $name(#[serde(with = "serde_bytes")] pub Vec<u8>);

        impl $name {
            const SCALAR: usize = std::mem::size_of::<$scalar>();
            const STRIDE: usize = 3 * Self::SCALAR;

            pub fn from_slice(items: &[[$scalar; 3]]) -> Self {
                let mut bytes = Vec::with_capacity(items.len() * Self::STRIDE);
                for v in items.iter().flatten() {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
                Self(bytes)
            }

            /// How many triples the blob holds, or why it is not whole; `what` names the field.
            pub fn len(&self, what: &'static str) -> Result<usize, BlobError> {
                if self.0.len() % Self::STRIDE != 0 {
                    return Err(BlobError::Ragged { what, len: self.0.len(), stride: Self::STRIDE });
                }
                Ok(self.0.len() / Self::STRIDE)
            }

            pub fn is_empty(&self) -> bool {
                self.0.is_empty()
            }

            /// Decodes the triples; `what` names the field in the error.
            pub fn to_vec(&self, what: &'static str) -> Result<Vec<[$scalar; 3]>, BlobError> {
                self.len(what)?;
                let scalar = |b: &[u8]| {
                    let mut raw = [0u8; std::mem::size_of::<$scalar>()];
                    raw.copy_from_slice(b);
                    <$scalar>::from_le_bytes(raw)
                };
                Ok(self
                    .0
                    .chunks_exact(Self::STRIDE)
                    .map(|c| {
                        let s = Self::SCALAR;
                        [scalar(&c[..s]), scalar(&c[s..2 * s]), scalar(&c[2 * s..])]
                    })
                    .collect())
            }
        }
    };
}

triple_blob!(
    /// xyz triples of f32 (points, normals, mesh vertices), little-endian.
    F32x3Blob, f32
);
triple_blob!(
    /// Triangles as index triples of u32, little-endian.
    U32x3Blob, u32
);

/// One byte per element (intensities, ring numbers) or per channel (rgb).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(transparent)]
pub struct U8Blob(#[serde(with = "serde_bytes")] pub Vec<u8>);

/// Scalars of f32 (a grid's heights), little-endian.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(transparent)]
pub struct F32Blob(#[serde(with = "serde_bytes")] pub Vec<u8>);

impl F32Blob {
    pub fn from_slice(items: &[f32]) -> Self {
        Self(items.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    /// Decodes the scalars; `what` names the field in the error.
    pub fn to_vec(&self, what: &'static str) -> Result<Vec<f32>, BlobError> {
        if !self.0.len().is_multiple_of(4) {
            return Err(BlobError::Ragged {
                what,
                len: self.0.len(),
                stride: 4,
            });
        }
        Ok(self
            .0
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_points_round_trip_bit_exact() {
        let pts = vec![[1.0f32, -2.5, 3.25], [f32::MIN_POSITIVE, f32::MAX, -0.0]];
        let blob = F32x3Blob::from_slice(&pts);
        assert_eq!(blob.0.len(), 24);
        assert_eq!(blob.to_vec("points").unwrap(), pts);
        // little-endian on the wire whatever the host
        assert_eq!(&blob.0[0..4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn ragged_blobs_are_errors() {
        let blob = F32x3Blob(vec![0; 13]);
        assert_eq!(
            blob.to_vec("points"),
            Err(BlobError::Ragged {
                what: "points",
                len: 13,
                stride: 12
            })
        );
        assert!(U32x3Blob(vec![0; 11]).len("indices").is_err());
    }
}
