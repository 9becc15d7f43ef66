//! The on-disk index cache: the built [`NuScenes`] index in bincode, keyed by a fingerprint of
//! the table files (name, size, modification time) and the index format version. A stale,
//! foreign or corrupt cache is ignored and rebuilt; the cache is written atomically (temp file
//! + rename), so a killed write never leaves a half file behind.

use crate::error::{DataError, Result};
use crate::index::NuScenes;
use crate::tables::TABLES;
use serde::{Deserialize, Serialize};
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

/// Bumped whenever the index layout changes.
const FORMAT: u32 = 1;
const MAGIC: &str = "bevcon-nuscenes-index";

/// Identity of a version folder's tables.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprint {
    format: u32,
    files: Vec<(String, u64, u128)>,
}

#[derive(Serialize, Deserialize)]
struct Header {
    magic: String,
    fingerprint: Fingerprint,
}

/// The fingerprint of `DATAROOT/VERSION`'s table files.
pub fn fingerprint(version_dir: &Path) -> Result<Fingerprint> {
    let mut files = Vec::with_capacity(TABLES.len());
    for t in TABLES {
        let p = version_dir.join(format!("{t}.json"));
        // A missing table is reported by the builder; fingerprint it as absent.
        let (len, mtime) = match std::fs::metadata(&p) {
            Ok(m) => {
                let mtime = m
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                    .map(|d| d.as_nanos())
                    .unwrap_or(0);
                (m.len(), mtime)
            }
            Err(_) => (u64::MAX, 0),
        };
        files.push((t.to_string(), len, mtime));
    }
    Ok(Fingerprint { format: FORMAT, files })
}

/// The default cache location: inside the version folder when it is writable, else in the
/// system temp directory under a name derived from the folder's path.
pub fn default_path(version_dir: &Path) -> PathBuf {
    let inside = version_dir.join(".bevcon-index.bin");
    let writable = std::fs::metadata(version_dir).map(|m| !m.permissions().readonly()).unwrap_or(false)
        && probe_writable(version_dir);
    if writable {
        return inside;
    }
    let abs = std::fs::canonicalize(version_dir).unwrap_or_else(|_| version_dir.to_path_buf());
    let h = crate::token::Token::from_name(&abs.display().to_string());
    std::env::temp_dir().join(format!("bevcon-index-{h}.bin"))
}

fn probe_writable(dir: &Path) -> bool {
    let probe = dir.join(format!(".bevcon-probe-{}", std::process::id()));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            true
        }
        Err(_) => false,
    }
}

/// Loads the cached index if its fingerprint matches; `None` otherwise (missing, stale,
/// corrupt).
pub fn load(path: &Path, fp: &Fingerprint) -> Option<NuScenes> {
    let f = std::fs::File::open(path).ok()?;
    let mut r = BufReader::with_capacity(1 << 20, f);
    let header: Header = bincode::deserialize_from(&mut r).ok()?;
    if header.magic != MAGIC || &header.fingerprint != fp {
        return None;
    }
    bincode::deserialize_from(&mut r).ok()
}

/// Writes the cache atomically. Failure to write is not fatal for opening a dataset (the
/// index is simply rebuilt next time); it is returned for callers that care.
pub fn try_store(path: &Path, fp: &Fingerprint, index: &NuScenes) -> Result<()> {
    let err = |m: String| DataError::Cache { path: path.to_path_buf(), message: m };
    let dir = path.parent().ok_or_else(|| err("no parent folder".into()))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        std::process::id()
    ));
    let result = (|| -> Result<()> {
        let f = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, f);
        let header = Header { magic: MAGIC.to_string(), fingerprint: fp.clone() };
        bincode::serialize_into(&mut w, &header).map_err(|e| err(e.to_string()))?;
        bincode::serialize_into(&mut w, index).map_err(|e| err(e.to_string()))?;
        let f = w.into_inner().map_err(|e| err(e.to_string()))?;
        f.sync_all().map_err(|e| DataError::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// [`try_store`], ignoring failure (a read-only dataset still opens).
pub(crate) fn store(path: &Path, _version_dir: &Path, fp: &Fingerprint, index: &NuScenes) {
    let _ = try_store(path, fp, index);
    let _ = std::io::stdout().flush();
}
