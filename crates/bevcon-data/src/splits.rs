//! Dataset splits: the official predefined scene lists and custom `splits.json` files, with the
//! devkit's rules.
//!
//! A predefined name (`train`, `val`, `test`, `mini_train`, `mini_val`, `train_detect`,
//! `train_track`) always means the official scene list and requires a version whose name ends
//! with the matching suffix (`trainval`, `test`, `mini`), exactly as the devkit's `load_gt`
//! asserts. Any other name is looked up in `DATAROOT/VERSION/splits.json`
//! (`{"name": ["scene-name", ...]}`), as the devkit's custom splits are.

use crate::error::{DataError, Result};
use crate::splits_table::PREDEFINED_SPLITS;
use std::collections::BTreeMap;
use std::path::Path;

/// Whether `name` is one of the devkit's predefined split names.
pub fn is_predefined(name: &str) -> bool {
    PREDEFINED_SPLITS.iter().any(|(n, _, _)| *n == name)
}

/// The official scene names of a predefined split, in the devkit's order, and the version
/// suffix it requires. `None` for other names.
pub fn predefined_scenes(name: &str) -> Option<(Vec<String>, &'static str)> {
    let (_, suffix, ranges) = PREDEFINED_SPLITS.iter().find(|(n, _, _)| *n == name)?;
    let names = ranges
        .iter()
        .flat_map(|&(a, b)| (a..=b).map(|i| format!("scene-{i:04}")))
        .collect();
    Some((names, suffix))
}

/// The names of the predefined splits.
pub fn predefined_names() -> Vec<&'static str> {
    PREDEFINED_SPLITS.iter().map(|(n, _, _)| *n).collect()
}

/// Reads `DATAROOT/VERSION/splits.json`, if present.
pub fn read_custom_splits(version_dir: &Path) -> Result<Option<BTreeMap<String, Vec<String>>>> {
    let path = version_dir.join("splits.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    let map: BTreeMap<String, Vec<String>> = serde_json::from_str(&text).map_err(|e| {
        DataError::Json {
            path: path.clone(),
            message: format!("expected {{\"split\": [\"scene-name\", ...]}}: {e}"),
        }
    })?;
    Ok(Some(map))
}

/// The scene names of a split for a dataset version, with the devkit's rules (see the module
/// docs). Errors name the split and say what is wrong (version mismatch, no splits.json, name
/// not in splits.json).
pub fn scene_names(split: &str, version: &str, version_dir: &Path) -> Result<Vec<String>> {
    if let Some((names, suffix)) = predefined_scenes(split) {
        if !version.ends_with(suffix) {
            return Err(DataError::Split {
                split: split.to_string(),
                message: format!(
                    "the predefined split '{split}' needs a version ending in '{suffix}', not \
                     '{version}' (custom splits need another name, in splits.json)"
                ),
            });
        }
        return Ok(names);
    }
    let path = version_dir.join("splits.json");
    let custom = read_custom_splits(version_dir)?.ok_or_else(|| DataError::Split {
        split: split.to_string(),
        message: format!(
            "not a predefined split ({}) and {} does not exist",
            predefined_names().join(", "),
            path.display()
        ),
    })?;
    custom.get(split).cloned().ok_or_else(|| DataError::Split {
        split: split.to_string(),
        message: format!(
            "not in {} (it has: {})",
            path.display(),
            custom.keys().cloned().collect::<Vec<_>>().join(", ")
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predefined_splits_have_official_sizes() {
        let sizes: Vec<(&str, usize)> = [
            ("train", 700),
            ("val", 150),
            ("test", 150),
            ("mini_train", 8),
            ("mini_val", 2),
            ("train_detect", 350),
            ("train_track", 350),
        ]
        .into();
        for (name, n) in sizes {
            assert_eq!(predefined_scenes(name).unwrap().0.len(), n, "{name}");
        }
        let (mini_val, suffix) = predefined_scenes("mini_val").unwrap();
        assert_eq!(mini_val, vec!["scene-0103", "scene-0916"]);
        assert_eq!(suffix, "mini");
        let (val, _) = predefined_scenes("val").unwrap();
        assert_eq!(val[0], "scene-0003");
    }

    #[test]
    fn predefined_split_needs_matching_version() {
        let dir = tempfile::tempdir().unwrap();
        let err = scene_names("val", "v1.0-mini", dir.path()).unwrap_err().to_string();
        assert!(err.contains("trainval"), "{err}");
        assert!(scene_names("mini_val", "v1.0-mini", dir.path()).is_ok());
    }

    #[test]
    fn custom_split_is_read_from_splits_json() {
        let dir = tempfile::tempdir().unwrap();
        let err = scene_names("synth_val", "v1.0-synth", dir.path()).unwrap_err().to_string();
        assert!(err.contains("splits.json"), "{err}");
        std::fs::write(dir.path().join("splits.json"), r#"{"synth_val": ["scene-0002"]}"#).unwrap();
        assert_eq!(scene_names("synth_val", "v1.0-synth", dir.path()).unwrap(), vec!["scene-0002"]);
        let err = scene_names("other", "v1.0-synth", dir.path()).unwrap_err().to_string();
        assert!(err.contains("synth_val"), "{err}");
    }
}
