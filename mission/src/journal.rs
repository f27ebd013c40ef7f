//! The mission journal: what the sequencer must not forget, in one SQLite file (WAL, every
//! commit synced), so that a sequencer killed at any moment resumes without placing a stone
//! twice or losing one.
//!
//! It holds the inventory (stone models as the protocol encodes them, schema-checked on read),
//! the as-built wall in placement order (a stone that falls is marked, not erased), the
//! sequencer's current intent (whatever it was about to do, written before it acts), and an
//! append-only event log. Changes that belong together (a stone placed, its intent done, the
//! event) go in one [`Journal::commit`], so a crash leaves all of them or none.

use std::path::{Path, PathBuf};

use cairn_protocol::messages::{PlacedStone, Pose, StoneModel};
use cairn_protocol::{DecodeError, EncodeError, Message, Stamped, decode, encode};
use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

/// The layout this build writes and reads (SQLite's `user_version`).
pub const SCHEMA_VERSION: i64 = 1;

/// Marks a SQLite file as a cairn journal (SQLite's `application_id`): "cair".
const APPLICATION_ID: i64 = 0x6361_6972;

const CREATE: &str = "
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE inventory (
    stone_id TEXT PRIMARY KEY,
    model BLOB NOT NULL,
    updated_ns INTEGER NOT NULL
);
CREATE TABLE as_built (
    stone_id TEXT PRIMARY KEY,
    placement INTEGER NOT NULL UNIQUE,
    tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
    qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL, qw REAL NOT NULL,
    placed_stamp_ns INTEGER NOT NULL,
    refined INTEGER NOT NULL,
    fallen_stamp_ns INTEGER
);
CREATE TABLE intent (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    body BLOB NOT NULL,
    updated_ns INTEGER NOT NULL
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp_ns INTEGER NOT NULL,
    kind TEXT NOT NULL,
    stone_id TEXT,
    detail TEXT NOT NULL
);
";

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("journal {path}: {source}")]
    Sqlite {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("{path} is not a cairn journal (SQLite application id {found:#x}, expected {APPLICATION_ID:#x})")]
    NotAJournal { path: PathBuf, found: i64 },
    #[error(
        "journal {path} has schema version {found}; this build reads version {SCHEMA_VERSION}: \
         finish or archive that mission with the build that wrote it, or start a new journal"
    )]
    SchemaVersion { path: PathBuf, found: i64 },
    #[error("journal {path}: cannot encode {what}: {source}")]
    Encode {
        path: PathBuf,
        what: String,
        #[source]
        source: EncodeError,
    },
    #[error("journal {path}: {what} does not decode: {source}")]
    Decode {
        path: PathBuf,
        what: String,
        #[source]
        source: DecodeError,
    },
    #[error("journal {path}: {what} is out of range ({detail})")]
    Corrupt {
        path: PathBuf,
        what: String,
        detail: String,
    },
}

/// One entry of the event log.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Increasing, never reused.
    pub id: u64,
    pub stamp_ns: u64,
    /// A stable name the report counts by (`grasp_failed`, `placed`, `service_absent`, ...).
    pub kind: String,
    pub stone_id: Option<String>,
    pub detail: String,
}

/// A placed stone as the journal keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct JournalPlacement {
    pub placed: PlacedStone,
    /// 0 for the first stone placed, then 1, 2, ...
    pub placement: u64,
    /// When the stone was found off the wall, if it was.
    pub fallen_stamp_ns: Option<u64>,
}

pub struct Journal {
    connection: Connection,
    path: PathBuf,
}

impl Journal {
    /// Opens the journal at `path`, creating it if there is none. Refuses a file that is not a
    /// cairn journal, or one of another schema version, saying which.
    pub fn open(path: &Path) -> Result<Self, JournalError> {
        let path = path.to_path_buf();
        let sqlite = |source| JournalError::Sqlite {
            path: path.clone(),
            source,
        };
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_CREATE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let connection = Connection::open_with_flags(&path, flags).map_err(sqlite)?;
        // A garbage file fails here ("file is not a database"), before anything is written.
        let application_id: i64 = connection
            .query_row("PRAGMA application_id", [], |row| row.get(0))
            .map_err(sqlite)?;
        let version: i64 = connection
            .query_row("PRAGMA user_version", [], |row| row.get(0))
            .map_err(sqlite)?;
        let tables: i64 = connection
            .query_row("SELECT count(*) FROM sqlite_master", [], |row| row.get(0))
            .map_err(sqlite)?;
        let fresh = application_id == 0 && version == 0 && tables == 0;
        if !fresh && application_id != APPLICATION_ID {
            return Err(JournalError::NotAJournal {
                path,
                found: application_id,
            });
        }
        if !fresh && version != SCHEMA_VERSION {
            return Err(JournalError::SchemaVersion { path, found: version });
        }
        // WAL: a commit is one append, readers never block the writer; FULL: a commit survives
        // power loss as well as a killed process.
        connection
            .pragma_update(None, "journal_mode", "WAL")
            .and_then(|_| connection.pragma_update(None, "synchronous", "FULL"))
            .and_then(|_| connection.busy_timeout(std::time::Duration::from_secs(5)))
            .map_err(sqlite)?;
        if fresh {
            connection
                .execute_batch(&format!(
                    "BEGIN; {CREATE} PRAGMA application_id = {APPLICATION_ID}; \
                     PRAGMA user_version = {SCHEMA_VERSION}; COMMIT;"
                ))
                .map_err(sqlite)?;
        }
        Ok(Self { connection, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Applies `change` in one transaction: all of it is durable when this returns `Ok`, and
    /// none of it if `change` fails or the process dies first.
    pub fn commit<R>(
        &mut self,
        change: impl FnOnce(&mut Change<'_>) -> Result<R, JournalError>,
    ) -> Result<R, JournalError> {
        let path = self.path.clone();
        let transaction = self.connection.transaction().map_err(|source| JournalError::Sqlite {
            path: path.clone(),
            source,
        })?;
        let mut writer = Change {
            transaction: &transaction,
            path: &path,
        };
        let result = change(&mut writer)?;
        transaction
            .commit()
            .map_err(|source| JournalError::Sqlite { path, source })?;
        Ok(result)
    }

    fn sqlite(&self) -> impl Fn(rusqlite::Error) -> JournalError + '_ {
        |source| JournalError::Sqlite {
            path: self.path.clone(),
            source,
        }
    }

    /// Every stone model in the inventory, by stone id.
    pub fn models(&self) -> Result<Vec<StoneModel>, JournalError> {
        let mut statement = self
            .connection
            .prepare("SELECT stone_id, model FROM inventory ORDER BY stone_id")
            .map_err(self.sqlite())?;
        let rows = statement
            .query_map([], |row| Ok((row.get::<_, String>(0)?, row.get::<_, Vec<u8>>(1)?)))
            .map_err(self.sqlite())?;
        let mut models = Vec::new();
        for row in rows {
            let (stone_id, bytes) = row.map_err(self.sqlite())?;
            let model = decode::<StoneModel>(&bytes).map_err(|source| JournalError::Decode {
                path: self.path.clone(),
                what: format!("the model of {stone_id}"),
                source,
            })?;
            models.push(model.body);
        }
        Ok(models)
    }

    /// The stones standing on the wall, in placement order: `placements` without the fallen.
    pub fn standing(&self) -> Result<Vec<JournalPlacement>, JournalError> {
        let mut placements = self.placements()?;
        placements.retain(|p| p.fallen_stamp_ns.is_none());
        Ok(placements)
    }

    /// The wall as built, in placement order, fallen stones included (see `fallen_stamp_ns`).
    pub fn placements(&self) -> Result<Vec<JournalPlacement>, JournalError> {
        let mut statement = self
            .connection
            .prepare(
                "SELECT stone_id, placement, tx, ty, tz, qx, qy, qz, qw, placed_stamp_ns, refined, fallen_stamp_ns \
                 FROM as_built ORDER BY placement",
            )
            .map_err(self.sqlite())?;
        let rows = statement
            .query_map([], |row| {
                Ok((
                    row.get::<_, String>(0)?,
                    row.get::<_, i64>(1)?,
                    [row.get::<_, f64>(2)?, row.get(3)?, row.get(4)?],
                    [row.get::<_, f64>(5)?, row.get(6)?, row.get(7)?, row.get(8)?],
                    row.get::<_, i64>(9)?,
                    row.get::<_, bool>(10)?,
                    row.get::<_, Option<i64>>(11)?,
                ))
            })
            .map_err(self.sqlite())?;
        let mut placements = Vec::new();
        for row in rows {
            let (stone_id, placement, translation, rotation_xyzw, placed_stamp_ns, refined, fallen) =
                row.map_err(self.sqlite())?;
            let unsigned = |what: &str, value: i64| {
                u64::try_from(value).map_err(|_| JournalError::Corrupt {
                    path: self.path.clone(),
                    what: format!("{what} of {stone_id}"),
                    detail: format!("{value} is negative"),
                })
            };
            placements.push(JournalPlacement {
                placement: unsigned("the placement number", placement)?,
                fallen_stamp_ns: fallen.map(|v| unsigned("the fall stamp", v)).transpose()?,
                placed: PlacedStone {
                    world_from_stone: Pose {
                        translation,
                        rotation_xyzw,
                    },
                    placed_stamp_ns: unsigned("the placement stamp", placed_stamp_ns)?,
                    refined,
                    stone_id,
                },
            });
        }
        Ok(placements)
    }

    /// The sequencer's last intent, if it wrote one: what it was doing when it stopped.
    pub fn intent<T: Message>(&self) -> Result<Option<T>, JournalError> {
        let bytes: Option<Vec<u8>> = self
            .connection
            .query_row("SELECT body FROM intent WHERE id = 1", [], |row| row.get(0))
            .optional()
            .map_err(self.sqlite())?;
        bytes
            .map(|bytes| {
                decode::<T>(&bytes)
                    .map(|stamped| stamped.body)
                    .map_err(|source| JournalError::Decode {
                        path: self.path.clone(),
                        what: "the intent".into(),
                        source,
                    })
            })
            .transpose()
    }

    /// Events after `after_id` (0: from the start), oldest first, at most `limit`.
    pub fn events(&self, after_id: u64, limit: usize) -> Result<Vec<Event>, JournalError> {
        let mut statement = self
            .connection
            .prepare("SELECT id, stamp_ns, kind, stone_id, detail FROM events WHERE id > ?1 ORDER BY id LIMIT ?2")
            .map_err(self.sqlite())?;
        let after = i64::try_from(after_id).unwrap_or(i64::MAX);
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let rows = statement
            .query_map(params![after, limit], |row| {
                Ok(Event {
                    id: row.get::<_, i64>(0)?.max(0) as u64,
                    stamp_ns: row.get::<_, i64>(1)?.max(0) as u64,
                    kind: row.get(2)?,
                    stone_id: row.get(3)?,
                    detail: row.get(4)?,
                })
            })
            .map_err(self.sqlite())?;
        rows.collect::<Result<_, _>>().map_err(self.sqlite())
    }

    /// How many events of each kind, for the report.
    pub fn event_counts(&self) -> Result<Vec<(String, u64)>, JournalError> {
        let mut statement = self
            .connection
            .prepare("SELECT kind, count(*) FROM events GROUP BY kind ORDER BY kind")
            .map_err(self.sqlite())?;
        let rows = statement
            .query_map([], |row| {
                Ok((row.get::<_, String>(0)?, row.get::<_, i64>(1)?.max(0) as u64))
            })
            .map_err(self.sqlite())?;
        rows.collect::<Result<_, _>>().map_err(self.sqlite())
    }

    /// A value the sequencer keeps about the mission as a whole (site id, design id, seed).
    pub fn meta(&self, key: &str) -> Result<Option<String>, JournalError> {
        self.connection
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |row| row.get(0))
            .optional()
            .map_err(self.sqlite())
    }
}

/// The changes of one [`Journal::commit`].
pub struct Change<'a> {
    transaction: &'a rusqlite::Transaction<'a>,
    path: &'a Path,
}

impl Change<'_> {
    fn sqlite(&self) -> impl Fn(rusqlite::Error) -> JournalError + '_ {
        |source| JournalError::Sqlite {
            path: self.path.to_path_buf(),
            source,
        }
    }

    fn encoded<T: Message + Clone>(&self, what: &str, stamp_ns: u64, body: &T) -> Result<Vec<u8>, JournalError> {
        // The envelope owns its body: the schema it writes is what `decode` checks on reading.
        let stamped = Stamped::new(0, stamp_ns, "world", "mission", body.clone());
        encode(&stamped).map_err(|source| JournalError::Encode {
            path: self.path.to_path_buf(),
            what: what.to_string(),
            source,
        })
    }

    /// Adds a stone's model to the inventory, or replaces the one it had (a rescan).
    pub fn put_model(&mut self, stamp_ns: u64, model: &StoneModel) -> Result<(), JournalError> {
        let bytes = self.encoded(&format!("the model of {}", model.stone_id), stamp_ns, model)?;
        self.transaction
            .execute(
                "INSERT INTO inventory (stone_id, model, updated_ns) VALUES (?1, ?2, ?3) \
                 ON CONFLICT (stone_id) DO UPDATE SET model = excluded.model, updated_ns = excluded.updated_ns",
                params![model.stone_id, bytes, clamp_i64(stamp_ns)],
            )
            .map_err(self.sqlite())?;
        Ok(())
    }

    /// Takes a stone's model out of the inventory (one journalled ahead of a move that did
    /// not happen); false if it had none.
    pub fn forget_model(&mut self, stone_id: &str) -> Result<bool, JournalError> {
        let changed = self
            .transaction
            .execute("DELETE FROM inventory WHERE stone_id = ?1", params![stone_id])
            .map_err(self.sqlite())?;
        Ok(changed > 0)
    }

    /// Records a stone on the wall: a new one goes after the last placed; one already there
    /// (a refined pose after a rescan, a stone put back) keeps its place in the order.
    pub fn put_placement(&mut self, placed: &PlacedStone) -> Result<(), JournalError> {
        let t = placed.world_from_stone.translation;
        let q = placed.world_from_stone.rotation_xyzw;
        self.transaction
            .execute(
                "INSERT INTO as_built (stone_id, placement, tx, ty, tz, qx, qy, qz, qw, placed_stamp_ns, refined) \
                 VALUES (?1, (SELECT coalesce(max(placement) + 1, 0) FROM as_built), ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10) \
                 ON CONFLICT (stone_id) DO UPDATE SET tx = excluded.tx, ty = excluded.ty, tz = excluded.tz, \
                 qx = excluded.qx, qy = excluded.qy, qz = excluded.qz, qw = excluded.qw, \
                 placed_stamp_ns = excluded.placed_stamp_ns, refined = excluded.refined, fallen_stamp_ns = NULL",
                params![
                    placed.stone_id,
                    t[0],
                    t[1],
                    t[2],
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    clamp_i64(placed.placed_stamp_ns),
                    placed.refined
                ],
            )
            .map_err(self.sqlite())?;
        Ok(())
    }

    /// Marks a placed stone as off the wall. Returns whether it was on it.
    pub fn mark_fallen(&mut self, stone_id: &str, stamp_ns: u64) -> Result<bool, JournalError> {
        let changed = self
            .transaction
            .execute(
                "UPDATE as_built SET fallen_stamp_ns = ?2 WHERE stone_id = ?1 AND fallen_stamp_ns IS NULL",
                params![stone_id, clamp_i64(stamp_ns)],
            )
            .map_err(self.sqlite())?;
        Ok(changed > 0)
    }

    /// Replaces the sequencer's intent: what it is about to do, written before it does it.
    pub fn set_intent<T: Message + Clone>(&mut self, stamp_ns: u64, intent: &T) -> Result<(), JournalError> {
        let bytes = self.encoded("the intent", stamp_ns, intent)?;
        self.transaction
            .execute(
                "INSERT INTO intent (id, body, updated_ns) VALUES (1, ?1, ?2) \
                 ON CONFLICT (id) DO UPDATE SET body = excluded.body, updated_ns = excluded.updated_ns",
                params![bytes, clamp_i64(stamp_ns)],
            )
            .map_err(self.sqlite())?;
        Ok(())
    }

    /// Appends an event; returns its id.
    pub fn event(
        &mut self,
        stamp_ns: u64,
        kind: &str,
        stone_id: Option<&str>,
        detail: &str,
    ) -> Result<u64, JournalError> {
        self.transaction
            .execute(
                "INSERT INTO events (stamp_ns, kind, stone_id, detail) VALUES (?1, ?2, ?3, ?4)",
                params![clamp_i64(stamp_ns), kind, stone_id, detail],
            )
            .map_err(self.sqlite())?;
        Ok(self.transaction.last_insert_rowid().max(0) as u64)
    }

    /// Sets a value about the mission as a whole.
    pub fn set_meta(&mut self, key: &str, value: &str) -> Result<(), JournalError> {
        self.transaction
            .execute(
                "INSERT INTO meta (key, value) VALUES (?1, ?2) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                params![key, value],
            )
            .map_err(self.sqlite())?;
        Ok(())
    }
}

/// SQLite integers are signed; site stamps stay below 2^63 until the year 2262.
fn clamp_i64(value: u64) -> i64 {
    i64::try_from(value).unwrap_or(i64::MAX)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use cairn_protocol::messages::{AsBuilt, MassProperties, TriangleMesh};

    fn model(id: &str, volume: f64) -> StoneModel {
        StoneModel {
            stone_id: id.into(),
            mesh: TriangleMesh::new(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], &[[0, 1, 2]]),
            mass: MassProperties {
                volume,
                mass: volume * 2700.0,
                density: 2700.0,
                centre_of_mass: [0.0; 3],
                inertia: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                mass_std_dev: 10.0,
            },
            world_from_stone: None,
            gripper_from_stone: None,
            faces: Vec::new(),
            edges: Vec::new(),
            convex_parts: Vec::new(),
            provenance: None,
        }
    }

    fn placed(id: &str, x: f64, refined: bool) -> PlacedStone {
        PlacedStone {
            stone_id: id.into(),
            world_from_stone: Pose {
                translation: [x, 2.0, 0.5],
                rotation_xyzw: [0.0, 0.0, 0.6, 0.8],
            },
            placed_stamp_ns: 42,
            refined,
        }
    }

    #[test]
    fn what_is_committed_is_there_after_reopening_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.sqlite");
        {
            let mut journal = Journal::open(&path).unwrap();
            journal
                .commit(|change| {
                    change.set_meta("site", "test")?;
                    change.put_model(1, &model("b", 0.2))?;
                    change.put_model(2, &model("a", 0.1))?;
                    change.put_placement(&placed("b", 1.0, false))?;
                    change.put_placement(&placed("a", 2.0, false))?;
                    change.set_intent(3, &AsBuilt::default())?;
                    change.event(3, "placed", Some("a"), "second stone")?;
                    Ok(())
                })
                .unwrap();
            // A refined pose keeps the stone's place in the order; a rescan replaces the model.
            journal
                .commit(|change| {
                    change.put_placement(&placed("b", 1.1, true))?;
                    change.put_model(4, &model("a", 0.15))
                })
                .unwrap();
        }
        let journal = Journal::open(&path).unwrap();
        assert_eq!(journal.meta("site").unwrap().as_deref(), Some("test"));
        let models = journal.models().unwrap();
        assert_eq!(
            models.iter().map(|m| m.stone_id.as_str()).collect::<Vec<_>>(),
            ["a", "b"]
        );
        assert_eq!(models[0].mass.volume, 0.15);
        let placements = journal.placements().unwrap();
        assert_eq!(placements.len(), 2);
        assert_eq!(placements[0].placed, placed("b", 1.1, true));
        assert_eq!(placements[1].placed, placed("a", 2.0, false));
        assert_eq!((placements[0].placement, placements[1].placement), (0, 1));
        assert_eq!(journal.intent::<AsBuilt>().unwrap(), Some(AsBuilt::default()));
        let events = journal.events(0, 10).unwrap();
        assert_eq!(events.len(), 1);
        assert_eq!(
            (events[0].kind.as_str(), events[0].stone_id.as_deref()),
            ("placed", Some("a"))
        );
    }

    #[test]
    fn a_change_that_fails_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let mut journal = Journal::open(&dir.path().join("j.sqlite")).unwrap();
        let result: Result<(), _> = journal.commit(|change| {
            change.put_model(1, &model("a", 0.1))?;
            change.put_placement(&placed("a", 0.0, false))?;
            Err(JournalError::Corrupt {
                path: PathBuf::new(),
                what: "test".into(),
                detail: "abandoned".into(),
            })
        });
        assert!(result.is_err());
        assert!(journal.models().unwrap().is_empty());
        assert!(journal.placements().unwrap().is_empty());
    }

    #[test]
    fn a_fallen_stone_stays_in_the_record_but_leaves_the_wall_and_a_wrong_intent_type_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut journal = Journal::open(&dir.path().join("j.sqlite")).unwrap();
        journal
            .commit(|change| {
                change.put_placement(&placed("a", 0.0, true))?;
                change.put_placement(&placed("b", 1.0, true))?;
                change.set_intent(1, &AsBuilt::default())
            })
            .unwrap();
        assert!(journal.commit(|change| change.mark_fallen("a", 9)).unwrap());
        let standing: Vec<String> = journal
            .standing()
            .unwrap()
            .into_iter()
            .map(|p| p.placed.stone_id)
            .collect();
        assert_eq!(standing, ["b"], "the wall that stands leaves the fallen stone out");
        assert!(!journal.commit(|change| change.mark_fallen("a", 10)).unwrap());
        assert!(!journal.commit(|change| change.mark_fallen("nope", 10)).unwrap());
        assert_eq!(journal.placements().unwrap()[0].fallen_stamp_ns, Some(9));
        let wrong = journal.intent::<StoneModel>().unwrap_err();
        assert!(matches!(wrong, JournalError::Decode { .. }), "{wrong}");
    }

    #[test]
    fn another_schema_version_or_file_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.sqlite");
        drop(Journal::open(&path).unwrap());
        Connection::open(&path)
            .unwrap()
            .pragma_update(None, "user_version", 7)
            .unwrap();
        let error = Journal::open(&path).err().unwrap();
        assert!(matches!(error, JournalError::SchemaVersion { found: 7, .. }), "{error}");
        assert!(error.to_string().contains("old.sqlite"), "{error}");

        let other = dir.path().join("other.sqlite");
        Connection::open(&other)
            .unwrap()
            .execute_batch("CREATE TABLE t (x INTEGER)")
            .unwrap();
        let error = Journal::open(&other).err().unwrap();
        assert!(matches!(error, JournalError::NotAJournal { found: 0, .. }), "{error}");

        let garbage = dir.path().join("garbage.sqlite");
        std::fs::write(&garbage, vec![0x5a_u8; 8192]).unwrap();
        let error = Journal::open(&garbage).err().unwrap();
        assert!(matches!(error, JournalError::Sqlite { .. }), "{error}");
        assert!(error.to_string().contains("garbage.sqlite"), "{error}");
    }

    /// The child half of the kill test: commits numbered stones until it is killed, printing
    /// each number once its commit has returned.
    #[test]
    fn journal_child_commits_until_killed() {
        let Some(path) = std::env::var_os("CAIRN_JOURNAL_CHILD") else {
            return; // Only runs as the child of the kill test.
        };
        use std::io::Write;
        let mut journal = Journal::open(Path::new(&path)).unwrap();
        let mut out = std::io::stdout();
        for n in 0.. {
            let id = format!("stone-{n:05}");
            journal
                .commit(|change| {
                    change.put_model(n, &model(&id, 0.1))?;
                    change.put_placement(&placed(&id, n as f64, false))?;
                    change.event(n, "placed", Some(&id), "")?;
                    Ok(())
                })
                .unwrap();
            writeln!(out, "committed {n}").unwrap();
            out.flush().unwrap();
        }
    }

    /// Killed with SIGKILL mid-stream, the journal holds every commit that returned and at most
    /// the one under way, whole: each stone's model, placement and event, or none of them.
    #[test]
    fn a_killed_writer_loses_no_commit_that_returned() {
        use std::io::{BufRead, BufReader};
        use std::process::{Command, Stdio};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("killed.sqlite");
        for (round, kill_after) in [3_u64, 40, 117].into_iter().enumerate() {
            let mut child = Command::new(std::env::current_exe().unwrap())
                .args([
                    "--exact",
                    "journal::tests::journal_child_commits_until_killed",
                    "--nocapture",
                ])
                .env("CAIRN_JOURNAL_CHILD", &path)
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            let stdout = child.stdout.take().unwrap();
            let mut last = None;
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
            for line in BufReader::new(stdout).lines() {
                let line = line.unwrap();
                if let Some(n) = line.strip_prefix("committed ") {
                    last = Some(n.trim().parse::<u64>().unwrap());
                    if last >= Some(kill_after) {
                        break;
                    }
                }
                assert!(
                    std::time::Instant::now() < deadline,
                    "round {round}: the child is too slow"
                );
            }
            child.kill().unwrap();
            child.wait().unwrap();
            let last = last.expect("the child committed nothing");

            let journal = Journal::open(&path).unwrap();
            let integrity: String = journal
                .connection
                .query_row("PRAGMA integrity_check", [], |row| row.get(0))
                .unwrap();
            assert_eq!(integrity, "ok");
            let models = journal.models().unwrap();
            let placements = journal.placements().unwrap();
            let events = journal.events(0, usize::MAX).unwrap();
            // Every commit that returned is there (the child may have made more before it died).
            assert!(
                models.len() as u64 > last,
                "round {round}: {} models after commit {last}",
                models.len()
            );
            // And each commit is whole: a stone's model, placement and event, or none of them.
            // (Each round restarts the numbering: rows are replaced, events add up.)
            let placed: Vec<&str> = placements.iter().map(|p| p.placed.stone_id.as_str()).collect();
            let modelled: Vec<&str> = models.iter().map(|m| m.stone_id.as_str()).collect();
            assert_eq!(placed, modelled, "round {round}");
            assert!(
                modelled
                    .iter()
                    .all(|id| events.iter().any(|e| e.stone_id.as_deref() == Some(*id))),
                "round {round}: a stone without its event"
            );
            let orders: Vec<u64> = placements.iter().map(|p| p.placement).collect();
            assert!(orders.windows(2).all(|w| w[0] < w[1]));
        }
    }
}
