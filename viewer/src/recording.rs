//! Reading a recording back: which entities a `.rrd` file holds, how many chunks of each and
//! how many bytes they take. For `cairn view --list FILE.rrd` (what makes a recording large)
//! and for the tests that check what a run recorded.

use std::collections::BTreeMap;
use std::path::Path;

use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("cannot open the recording {path}: {source}")]
    Open { path: String, source: std::io::Error },
    #[error("the recording {path} does not decode after {decoded} messages: {detail}")]
    Decode {
        path: String,
        decoded: usize,
        detail: String,
    },
}

/// What one entity of a recording holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EntityRecord {
    /// The chunks logged to it.
    pub chunks: usize,
    /// Their size decoded (Arrow buffers), bytes: the file is this or less, compressed.
    pub bytes: usize,
}

/// Every entity path of the recording at `path` (the data, not the blueprint; without the
/// leading `/`) with the chunks logged to it and their size.
pub fn entities(path: &Path) -> Result<BTreeMap<String, EntityRecord>, RecordingError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|source| RecordingError::Open {
        path: name.clone(),
        source,
    })?;
    let mut out = BTreeMap::new();
    let mut decoded = 0;
    for message in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        let message = message.map_err(|e| RecordingError::Decode {
            path: name.clone(),
            decoded,
            detail: e.to_string(),
        })?;
        decoded += 1;
        let LogMsg::ArrowMsg(store, arrow) = message else {
            continue;
        };
        if store.kind() != rerun::StoreKind::Recording {
            continue;
        }
        let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| RecordingError::Decode {
            path: name.clone(),
            decoded,
            detail: e.to_string(),
        })?;
        let entity = chunk.entity_path().to_string();
        let record: &mut EntityRecord = out.entry(entity.trim_start_matches('/').to_string()).or_default();
        record.chunks += 1;
        record.bytes += arrow.batch.get_array_memory_size();
    }
    if decoded == 0 {
        return Err(RecordingError::Decode {
            path: name,
            decoded,
            detail: "no messages: not a rerun recording, or an empty one".into(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_recording_reads_back_its_entities_and_garbage_is_refused() {
        let dir = std::env::temp_dir().join(format!("cairn-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.rrd");
        {
            let rec = rerun::RecordingStreamBuilder::new("cairn-test").save(&path).unwrap();
            rec.log("world/map/points", &rerun::Points3D::new([[0.0, 0.0, 0.0]]))
                .unwrap();
            rec.log("world/map/points", &rerun::Points3D::new([[1.0, 0.0, 0.0]]))
                .unwrap();
            rec.log("mission/log", &rerun::TextLog::new("hello")).unwrap();
            rec.flush_blocking().unwrap();
        }
        let found = entities(&path).unwrap();
        let map = found.get("world/map/points").copied().unwrap_or_default();
        // Two points of three f32 at least, and a little more for the chunk's own columns.
        assert!(map.chunks >= 1 && map.bytes >= 24, "{found:?}");
        assert!(found.contains_key("mission/log"), "{found:?}");
        std::fs::write(&path, b"not a recording").unwrap();
        assert!(matches!(entities(&path), Err(RecordingError::Decode { .. })));
        assert!(matches!(
            entities(&dir.join("none.rrd")),
            Err(RecordingError::Open { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
