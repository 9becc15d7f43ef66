//! The nuScenes detection submission file (`{"meta": {...}, "results": {sample_token:
//! [box, ...]}}`): a fast, validating reader and a writer.
//!
//! Reading follows the devkit's `load_prediction` and `DetectionBox`: `results` must be an
//! object of lists; each box needs `sample_token`, `translation` (3 numbers, no NaN), `size`
//! (3 numbers, no NaN), `rotation` (4 numbers, no NaN), `velocity` (2 numbers, NaN allowed),
//! `detection_name` (a detection class), `detection_score` (a number, not NaN) and
//! `attribute_name` (`""` or an attribute name); `num_pts` and `ego_translation` are optional
//! (`num_pts` truncated to an integer as Python's `int()` does; `ego_translation` is checked
//! and then recomputed); other fields are ignored. Bare `NaN` / `Infinity` literals are
//! accepted, as Python's `json` does. At most `max_boxes_per_sample` boxes per sample.
//!
//! Stricter than the devkit (which only fails later, or silently mis-evaluates): a box's
//! `sample_token` must equal its key in `results`, `detection_score` is required (the devkit
//! would default it to -1) and sizes must be > 0 (the devkit asserts it when such a box is
//! matched).
//!
//! The key order of `results` is kept (it decides score ties); a sample key given twice keeps
//! its first position and its last value, like a Python dict.
//!
//! Speed: one pass over the bytes finds each sample's span, then the samples are parsed in
//! parallel, each by a fast parser for well-formed boxes ([`crate::fastparse`]) that hands
//! anything unusual (and every error) to the serde-based parser here.

use crate::boxes::{intern_attribute, DetectionBox, EvalBoxes};
use crate::error::{EvalError, Result};
use crate::pyjson::{sanitize_non_finite, PyFloat, PyJson};
use bevcon_data::boxes::DetectionClass;
use indexmap::IndexMap;
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use std::cell::Cell;
use std::fmt;
use std::path::Path;

/// A parsed submission: its `meta` object (kept verbatim for `metrics_summary.json`) and its
/// boxes, samples in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct Submission {
    /// The `meta` object.
    pub meta: PyJson,
    /// The predicted boxes (`ego_translation` zero until [`crate::loaders::add_center_dist`]).
    pub results: EvalBoxes,
}

/// The standard `meta` of a camera-only submission.
pub fn camera_meta() -> PyJson {
    PyJson::Dict(vec![
        ("use_camera".into(), PyJson::Bool(true)),
        ("use_lidar".into(), PyJson::Bool(false)),
        ("use_radar".into(), PyJson::Bool(false)),
        ("use_map".into(), PyJson::Bool(false)),
        ("use_external".into(), PyJson::Bool(false)),
    ])
}

/// Reads and validates a results file.
pub fn read_results(path: &Path, max_boxes_per_sample: usize) -> Result<Submission> {
    let bytes = std::fs::read(path).map_err(|e| EvalError::io(path, e))?;
    parse_results(&bytes, max_boxes_per_sample, path)
}

/// Parses and validates a results file's bytes (`path` only names it in errors).
pub fn parse_results(bytes: &[u8], max_boxes_per_sample: usize, path: &Path) -> Result<Submission> {
    let json_err = |message: String| EvalError::Json { path: path.to_path_buf(), message };
    // The scan runs on one thread and hands batches of samples to the others as it goes.
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Vec<DetectionBox>>)>();
    let mut scanned: Option<Result<Top, String>> = None;
    rayon::scope(|sc| {
        let spawn = |batch: Vec<(usize, String, Span)>| {
            let tx = tx.clone();
            sc.spawn(move |_| {
                for (k, token, span) in batch {
                    // A send fails only when the receiver is gone, i.e. never here.
                    let _ = tx.send((k, parse_entry(&token, bytes, span, max_boxes_per_sample)));
                }
            });
        };
        let mut batch = Vec::new();
        let mut on_entry = |k: usize, token: &str, span: Span| {
            batch.push((k, token.to_string(), span));
            if batch.len() >= 16 {
                spawn(std::mem::take(&mut batch));
            }
        };
        scanned = Some(scan_top(bytes, &mut on_entry));
        spawn(batch);
    });
    drop(tx);
    let top = scanned.unwrap_or_else(|| Err("scan did not run".into())).map_err(json_err)?;
    let mut parsed: Vec<Option<Result<Vec<DetectionBox>>>> = (0..top.entries.len()).map(|_| None).collect();
    for (k, r) in rx {
        if let Some(slot) = parsed.get_mut(k) {
            *slot = Some(r);
        }
    }
    let meta_span =
        top.meta.ok_or_else(|| EvalError::ResultsLayout("no field `meta`".into()))?;
    let Some(generation) = top.results_generation else {
        return Err(EvalError::ResultsLayout(
            "no field `results` (the result format changed: see the nuScenes detection docs)".into(),
        ));
    };
    let meta_bytes = &bytes[meta_span.0..meta_span.1];
    let meta: serde_json::Value = match sanitize_non_finite(meta_bytes) {
        Some(clean) => serde_json::from_slice(&clean),
        None => serde_json::from_slice(meta_bytes),
    }
    .map_err(|e| json_err(format!("meta: {e}")))?;
    if !meta.is_object() {
        return Err(EvalError::ResultsLayout("`meta` must be an object".into()));
    }
    // Python dict semantics: the last `results` object counts; a repeated sample key keeps its
    // first position and its last value.
    let mut order: IndexMap<&str, usize> = IndexMap::new();
    for (k, (g, token)) in top.entries.iter().enumerate() {
        if *g == generation {
            order.insert(token.as_str(), k);
        }
    }
    let mut results = EvalBoxes::new();
    results.samples.reserve(order.len());
    for (token, k) in order {
        let boxes = parsed[k].take().unwrap_or_else(|| Err(EvalError::ResultsLayout(format!("sample {token} was not parsed"))))?;
        results.samples.insert(token.to_string(), boxes);
    }
    Ok(Submission { meta: PyJson::from_serde(&meta), results })
}

/// Parses one sample's list: the fast parser first, the validating one for anything else.
fn parse_entry(token: &str, bytes: &[u8], span: Span, max_boxes: usize) -> Result<Vec<DetectionBox>> {
    let raw = &bytes[span.0..span.1];
    let boxes = match crate::fastparse::parse_sample(token, raw) {
        Some(b) => b,
        None => match sanitize_non_finite(raw) {
            Some(clean) => parse_sample(token, &clean)?,
            None => parse_sample(token, raw)?,
        },
    };
    if boxes.len() > max_boxes {
        return Err(EvalError::ResultsBox {
            sample: token.to_string(),
            box_index: None,
            message: format!("{} boxes; at most {max_boxes} per sample are allowed", boxes.len()),
        });
    }
    Ok(boxes)
}

/// Writes a submission compactly (bare `NaN` for unknown velocities, as Python's `json`
/// does). Boxes carry the 8 standard fields.
pub fn write_results(path: &Path, sub: &Submission) -> Result<()> {
    std::fs::write(path, results_to_string(sub)).map_err(|e| EvalError::io(path, e))
}

/// The text [`write_results`] writes.
pub fn results_to_string(sub: &Submission) -> String {
    use crate::pyjson::{push_py_float, push_py_str};
    let mut out = String::with_capacity(64 + sub.results.num_boxes() * 400);
    out.push_str("{\"meta\":");
    out.push_str(&sub.meta.dump(None));
    out.push_str(",\"results\":{");
    let floats = |out: &mut String, v: &[f64]| {
        out.push('[');
        for (i, x) in v.iter().enumerate() {
            if i > 0 {
                out.push(',');
            }
            push_py_float(out, *x);
        }
        out.push(']');
    };
    for (si, (token, boxes)) in sub.results.samples.iter().enumerate() {
        if si > 0 {
            out.push(',');
        }
        push_py_str(&mut out, token);
        out.push_str(":[");
        for (bi, b) in boxes.iter().enumerate() {
            if bi > 0 {
                out.push(',');
            }
            out.push_str("{\"sample_token\":");
            push_py_str(&mut out, token);
            out.push_str(",\"translation\":");
            floats(&mut out, &b.translation);
            out.push_str(",\"size\":");
            floats(&mut out, &b.size);
            out.push_str(",\"rotation\":");
            floats(&mut out, &b.rotation);
            out.push_str(",\"velocity\":");
            floats(&mut out, &b.velocity);
            out.push_str(",\"detection_name\":");
            push_py_str(&mut out, b.detection_name.name());
            out.push_str(",\"detection_score\":");
            push_py_float(&mut out, b.detection_score);
            out.push_str(",\"attribute_name\":");
            push_py_str(&mut out, b.attribute_name);
            out.push('}');
        }
        out.push(']');
    }
    out.push_str("}}");
    out
}

/// Restricts a submission to the evaluated split's samples, as the devkit does.
///
/// `predefined = true` (a predefined split name, the devkit's `load_prediction`): the results
/// must hold exactly the split's samples; their file order is kept. `predefined = false` (a
/// custom split, `load_prediction_of_sample_tokens`): every split sample must be present;
/// others are ignored; the order becomes the split's order.
pub fn select_split(results: EvalBoxes, split_tokens: &[String], predefined: bool) -> Result<EvalBoxes> {
    let missing = |t: &str| EvalError::SampleMismatch {
        sample: t.to_string(),
        message: "a sample of the split has no entry in `results` (every sample must be present, possibly with [])".into(),
    };
    if predefined {
        let split: std::collections::HashSet<&str> = split_tokens.iter().map(|s| s.as_str()).collect();
        if let Some(t) = results.sample_tokens().find(|t| !split.contains(t)) {
            return Err(EvalError::SampleMismatch {
                sample: t.to_string(),
                message: "`results` holds a sample that is not in the split".into(),
            });
        }
        if let Some(t) = split_tokens.iter().find(|t| !results.samples.contains_key(t.as_str())) {
            return Err(missing(t));
        }
        Ok(results)
    } else {
        let mut all = results.samples;
        let mut out = EvalBoxes::new();
        for t in split_tokens {
            let boxes = all.swap_remove(t.as_str()).ok_or_else(|| missing(t))?;
            out.samples.insert(t.clone(), boxes);
        }
        Ok(out)
    }
}

// ---------------------------------------------------------------------------------------
// The top-level scan.

type Span = (usize, usize);

#[derive(Default)]
struct Top {
    meta: Option<Span>,
    /// Every `results` entry seen: (which `results` object, sample token).
    entries: Vec<(usize, String)>,
    /// The index of the last `results` object, if any.
    results_generation: Option<usize>,
}

struct Scanner<'a> {
    b: &'a [u8],
    i: usize,
}

impl Scanner<'_> {
    fn ws(&mut self) {
        while self.i < self.b.len() && matches!(self.b[self.i], b' ' | b'\n' | b'\r' | b'\t') {
            self.i += 1;
        }
    }

    fn err(&self, what: &str) -> String {
        format!("byte {}: {what}", self.i)
    }

    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    fn eat_byte(&mut self, c: u8) -> Result<(), String> {
        self.ws();
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(self.err(&format!("expected '{}'", c as char)))
        }
    }

    /// A string starting at `self.i` (after whitespace); returns its decoded value.
    fn string(&mut self) -> Result<String, String> {
        self.ws();
        let start = self.i;
        if self.peek() != Some(b'"') {
            return Err(self.err("expected a string"));
        }
        self.i += 1;
        let mut escaped = false;
        loop {
            match self.peek() {
                None => return Err(self.err("unterminated string")),
                Some(b'\\') => {
                    escaped = true;
                    self.i += 2;
                }
                Some(b'"') => {
                    self.i += 1;
                    break;
                }
                Some(_) => self.i += 1,
            }
        }
        let raw = &self.b[start..self.i];
        if escaped {
            serde_json::from_slice::<String>(raw).map_err(|e| format!("byte {start}: {e}"))
        } else {
            std::str::from_utf8(&raw[1..raw.len() - 1])
                .map(|s| s.to_string())
                .map_err(|_| format!("byte {start}: invalid UTF-8"))
        }
    }

    /// Skips one value; returns its span (bare NaN / Infinity literals are dealt with later,
    /// only where the fast parser defers).
    fn skip_value(&mut self) -> Result<Span, String> {
        self.ws();
        let start = self.i;
        let b = self.b;
        match self.peek() {
            None => return Err(self.err("unexpected end of file")),
            Some(b'"') => {
                self.string()?;
            }
            Some(open @ (b'[' | b'{')) => {
                let close = if open == b'[' { b']' } else { b'}' };
                let n = b.len();
                let mut i = self.i + 1;
                let mut depth = 1usize;
                loop {
                    // Only quotes and this container's brackets matter for its extent; skip
                    // 8 bytes at a time while none of them is one.
                    while i + 8 <= n {
                        let mut w = [0u8; 8];
                        w.copy_from_slice(&b[i..i + 8]);
                        let x = u64::from_le_bytes(w);
                        if has_byte(x, b'"') | has_byte(x, open) | has_byte(x, close) != 0 {
                            break;
                        }
                        i += 8;
                    }
                    while i < n && b[i] != b'"' && b[i] != open && b[i] != close {
                        i += 1;
                    }
                    if i >= n {
                        self.i = n;
                        return Err(self.err("unexpected end of file"));
                    }
                    let c = b[i];
                    i += 1;
                    if c == b'"' {
                        while i < n && b[i] != b'"' {
                            i += if b[i] == b'\\' { 2 } else { 1 };
                        }
                        i += 1;
                    } else if c == open {
                        depth += 1;
                    } else {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                }
                self.i = i.min(n);
            }
            Some(_) => {
                while let Some(c) = self.peek() {
                    if matches!(c, b',' | b'}' | b']' | b' ' | b'\n' | b'\r' | b'\t') {
                        break;
                    }
                    self.i += 1;
                }
                if self.i == start {
                    return Err(self.err("expected a value"));
                }
            }
        }
        Ok((start, self.i))
    }
}

/// Non-zero iff some byte of `x` equals `c` (the classic SWAR zero-byte test).
#[inline]
fn has_byte(x: u64, c: u8) -> u64 {
    const LO: u64 = 0x0101_0101_0101_0101;
    const HI: u64 = 0x8080_8080_8080_8080;
    let v = x ^ (LO * c as u64);
    v.wrapping_sub(LO) & !v & HI
}

/// Scans the top-level object; calls `on_entry(k, token, span)` for the `k`-th entry
/// of any `results` object as soon as it is found.
fn scan_top(b: &[u8], on_entry: &mut dyn FnMut(usize, &str, Span)) -> Result<Top, String> {
    let mut s = Scanner { b, i: 0 };
    let mut top = Top::default();
    s.eat_byte(b'{')?;
    s.ws();
    if s.peek() == Some(b'}') {
        s.i += 1;
    } else {
        loop {
            let key = s.string()?;
            s.eat_byte(b':')?;
            s.ws();
            if key == "results" {
                if s.peek() != Some(b'{') {
                    return Err(s.err("`results` must be an object {sample_token: [boxes]}"));
                }
                s.i += 1;
                let generation = top.results_generation.map_or(0, |g| g + 1);
                top.results_generation = Some(generation);
                s.ws();
                if s.peek() == Some(b'}') {
                    s.i += 1;
                } else {
                    loop {
                        let token = s.string()?;
                        s.eat_byte(b':')?;
                        let span = s.skip_value()?;
                        on_entry(top.entries.len(), &token, span);
                        top.entries.push((generation, token));
                        s.ws();
                        match s.peek() {
                            Some(b',') => s.i += 1,
                            Some(b'}') => {
                                s.i += 1;
                                break;
                            }
                            _ => return Err(s.err("expected ',' or '}' in `results`")),
                        }
                    }
                }
            } else {
                let v = s.skip_value()?;
                if key == "meta" {
                    top.meta = Some(v);
                }
            }
            s.ws();
            match s.peek() {
                Some(b',') => s.i += 1,
                Some(b'}') => {
                    s.i += 1;
                    break;
                }
                _ => return Err(s.err("expected ',' or '}'")),
            }
        }
    }
    s.ws();
    if s.i != b.len() {
        return Err(s.err("trailing characters after the top-level object"));
    }
    Ok(top)
}

// ---------------------------------------------------------------------------------------
// One sample's list of boxes.

/// serde_json's message without its " at line L column C" suffix (positions are relative to
/// the sample's span, so they would mislead).
fn strip_position(e: &serde_json::Error) -> String {
    let s = e.to_string();
    match s.rsplit_once(" at line ") {
        Some((m, _)) => m.to_string(),
        None => s,
    }
}

fn parse_sample(token: &str, raw: &[u8]) -> Result<Vec<DetectionBox>> {
    let failed_at = Cell::new(None);
    let mut de = serde_json::Deserializer::from_slice(raw);
    let res = SampleSeed { key: token, failed_at: &failed_at }.deserialize(&mut de).and_then(|v| {
        de.end()?;
        Ok(v)
    });
    res.map_err(|e| EvalError::ResultsBox {
        sample: token.to_string(),
        box_index: failed_at.get(),
        message: strip_position(&e),
    })
}

struct SampleSeed<'k> {
    key: &'k str,
    failed_at: &'k Cell<Option<usize>>,
}

impl<'de> DeserializeSeed<'de> for SampleSeed<'_> {
    type Value = Vec<DetectionBox>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for SampleSeed<'_> {
    type Value = Vec<DetectionBox>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a list of boxes")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0));
        loop {
            match seq.next_element_seed(BoxSeed { key: self.key }) {
                Ok(Some(b)) => out.push(b),
                Ok(None) => break,
                Err(e) => {
                    self.failed_at.set(Some(out.len()));
                    return Err(e);
                }
            }
        }
        Ok(out)
    }
}

#[derive(serde::Deserialize)]
#[serde(field_identifier, rename_all = "snake_case")]
enum Field {
    SampleToken,
    Translation,
    Size,
    Rotation,
    Velocity,
    EgoTranslation,
    NumPts,
    DetectionName,
    DetectionScore,
    AttributeName,
    #[serde(other)]
    Other,
}

struct BoxSeed<'k> {
    key: &'k str,
}

impl<'de> DeserializeSeed<'de> for BoxSeed<'_> {
    type Value = DetectionBox;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

fn field_err<E: de::Error>(name: &str, e: impl fmt::Display) -> E {
    let s = e.to_string();
    let s = s.rsplit_once(" at line ").map_or(s.as_str(), |(m, _)| m).to_string();
    E::custom(format!("field `{name}`: {s}"))
}

impl<'de> Visitor<'de> for BoxSeed<'_> {
    type Value = DetectionBox;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a box object")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut token = false;
        let mut translation = None;
        let mut size = None;
        let mut rotation = None;
        let mut velocity = None;
        let mut ego = None;
        let mut num_pts: Option<f64> = None;
        let mut name = None;
        let mut score = None;
        let mut attr = None;
        while let Some(k) = map.next_key::<Field>()? {
            match k {
                Field::SampleToken => {
                    map.next_value_seed(TokenCheck(self.key)).map_err(|e| field_err("sample_token", e))?;
                    token = true;
                }
                Field::Translation => {
                    translation = Some(map.next_value::<Floats<3>>().map_err(|e| field_err("translation", e))?.0)
                }
                Field::Size => size = Some(map.next_value::<Floats<3>>().map_err(|e| field_err("size", e))?.0),
                Field::Rotation => {
                    rotation = Some(map.next_value::<Floats<4>>().map_err(|e| field_err("rotation", e))?.0)
                }
                Field::Velocity => {
                    velocity = Some(map.next_value::<Floats<2>>().map_err(|e| field_err("velocity", e))?.0)
                }
                Field::EgoTranslation => {
                    ego = Some(map.next_value::<Floats<3>>().map_err(|e| field_err("ego_translation", e))?.0)
                }
                Field::NumPts => num_pts = Some(map.next_value::<PyFloat>().map_err(|e| field_err("num_pts", e))?.0),
                Field::DetectionName => {
                    name = Some(map.next_value_seed(ClassName).map_err(|e| field_err("detection_name", e))?)
                }
                Field::DetectionScore => {
                    score = Some(map.next_value::<PyFloat>().map_err(|e| field_err("detection_score", e))?.0)
                }
                Field::AttributeName => {
                    attr = Some(map.next_value_seed(AttrName).map_err(|e| field_err("attribute_name", e))?)
                }
                Field::Other => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
        }
        let missing = |f: &str| A::Error::custom(format!("field `{f}`: missing"));
        if !token {
            return Err(missing("sample_token"));
        }
        let translation: [f64; 3] = translation.ok_or_else(|| missing("translation"))?;
        let size: [f64; 3] = size.ok_or_else(|| missing("size"))?;
        let rotation: [f64; 4] = rotation.ok_or_else(|| missing("rotation"))?;
        let velocity: [f64; 2] = velocity.ok_or_else(|| missing("velocity"))?;
        let detection_name = name.ok_or_else(|| missing("detection_name"))?;
        let detection_score = score.ok_or_else(|| missing("detection_score"))?;
        let attribute_name = attr.ok_or_else(|| missing("attribute_name"))?;
        let no_nan = |f: &str, v: &[f64]| {
            if v.iter().any(|x| x.is_nan()) {
                Err(A::Error::custom(format!("field `{f}`: may not be NaN")))
            } else {
                Ok(())
            }
        };
        no_nan("translation", &translation)?;
        no_nan("size", &size)?;
        no_nan("rotation", &rotation)?;
        no_nan("detection_score", &[detection_score])?;
        if let Some(e) = &ego {
            no_nan("ego_translation", e)?;
        }
        if size.iter().any(|&s| s <= 0.0) {
            return Err(A::Error::custom(format!("field `size`: must be > 0, got {size:?}")));
        }
        let num_pts = match num_pts {
            None => -1,
            Some(x) if x.is_finite() => x.trunc() as i64,
            Some(x) => return Err(A::Error::custom(format!("field `num_pts`: {x} is not an integer"))),
        };
        Ok(DetectionBox {
            translation,
            size,
            rotation,
            velocity,
            ego_translation: [0.0; 3],
            num_pts,
            detection_name,
            detection_score,
            attribute_name,
        })
    }
}

/// Checks that a string equals the expected sample token.
struct TokenCheck<'k>(&'k str);

impl<'de> DeserializeSeed<'de> for TokenCheck<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_str(self)
    }
}

impl Visitor<'_> for TokenCheck<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("the sample token string")
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<(), E> {
        if v == self.0 {
            Ok(())
        } else {
            Err(E::custom(format!("`{v}` differs from the sample's key in `results`")))
        }
    }
}

struct ClassName;

impl<'de> DeserializeSeed<'de> for ClassName {
    type Value = DetectionClass;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<DetectionClass, D::Error> {
        d.deserialize_str(self)
    }
}

impl Visitor<'_> for ClassName {
    type Value = DetectionClass;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a detection class name")
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<DetectionClass, E> {
        DetectionClass::from_name(v).ok_or_else(|| E::custom(format!("unknown detection_name `{v}`")))
    }
}

struct AttrName;

impl<'de> DeserializeSeed<'de> for AttrName {
    type Value = &'static str;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<&'static str, D::Error> {
        d.deserialize_str(self)
    }
}

impl Visitor<'_> for AttrName {
    type Value = &'static str;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("\"\" or an attribute name")
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<&'static str, E> {
        intern_attribute(v).ok_or_else(|| E::custom(format!("unknown attribute_name `{v}`")))
    }
}

/// Exactly `N` numbers.
struct Floats<const N: usize>([f64; N]);

impl<'de, const N: usize> de::Deserialize<'de> for Floats<N> {
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> Visitor<'de> for V<N> {
            type Value = Floats<N>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                write!(f, "a list of {N} numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Floats<N>, A::Error> {
                let mut out = [0.0; N];
                let mut n = 0usize;
                while let Some(PyFloat(x)) = seq.next_element::<PyFloat>()? {
                    if n < N {
                        out[n] = x;
                    }
                    n += 1;
                }
                if n != N {
                    return Err(A::Error::custom(format!("expected {N} numbers, got {n}")));
                }
                Ok(Floats(out))
            }
        }
        d.deserialize_seq(V::<N>)
    }
}

use de::Error as _;

#[cfg(test)]
mod tests {
    use super::*;

    const T1: &str = "0123456789abcdef0123456789abcdef";
    const T2: &str = "fedcba9876543210fedcba9876543210";

    fn box_json(token: &str, extra: &str) -> String {
        format!(
            r#"{{"sample_token": "{token}", "translation": [1, 2.5, 3], "size": [1.9, 4.6, 1.7],
               "rotation": [1, 0, 0, 0], "velocity": [NaN, 0.5], "detection_name": "car",
               "detection_score": 0.75, "attribute_name": "vehicle.parked"{extra}}}"#
        )
    }

    fn file(results: &str) -> String {
        format!(r#"{{"meta": {{"use_camera": true, "use_lidar": false}}, "results": {{{results}}}}}"#)
    }

    fn parse(text: &str) -> Result<Submission> {
        parse_results(text.as_bytes(), 500, Path::new("r.json"))
    }

    #[test]
    fn results_keep_file_order_and_read_nan_velocity() {
        let text = file(&format!(r#""{T2}": [{}], "{T1}": []"#, box_json(T2, "")));
        let sub = parse(&text).unwrap();
        let keys: Vec<&str> = sub.results.sample_tokens().collect();
        assert_eq!(keys, vec![T2, T1]);
        let b = sub.results.get(T2)[0];
        assert!(b.velocity[0].is_nan());
        assert_eq!(b.velocity[1], 0.5);
        assert_eq!(b.translation, [1.0, 2.5, 3.0]);
        assert_eq!(b.num_pts, -1);
        assert_eq!(b.attribute_name, "vehicle.parked");
        assert_eq!(sub.meta.dump(None), r#"{"use_camera":true,"use_lidar":false}"#);
    }

    #[test]
    fn results_round_trip_through_writer() {
        let text = file(&format!(r#""{T1}": [{}, {}]"#, box_json(T1, ""), box_json(T1, r#", "num_pts": 3.7"#)));
        let sub = parse(&text).unwrap();
        assert_eq!(sub.results.get(T1)[1].num_pts, 3);
        let again = parse(&results_to_string(&sub)).unwrap();
        assert_eq!(again.results.get(T1)[0].translation, sub.results.get(T1)[0].translation);
        assert!(again.results.get(T1)[0].velocity[0].is_nan());
        assert_eq!(again.results.get(T1).len(), 2);
    }

    #[test]
    fn results_errors_name_sample_box_and_field() {
        let bad = box_json(T1, "").replace(r#""attribute_name": "vehicle.parked""#, r#""x": 1"#);
        let err = parse(&file(&format!(r#""{T1}": [{}, {bad}]"#, box_json(T1, "")))).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(T1) && msg.contains("box 1") && msg.contains("attribute_name"), "{msg}");

        let bad = box_json(T1, "").replace(r#""detection_score": 0.75"#, r#""detection_score": NaN"#);
        let msg = parse(&file(&format!(r#""{T1}": [{bad}]"#))).unwrap_err().to_string();
        assert!(msg.contains("detection_score") && msg.contains("NaN"), "{msg}");

        let bad = box_json(T1, "").replace(r#""size": [1.9, 4.6, 1.7]"#, r#""size": [1.9, 4.6]"#);
        let msg = parse(&file(&format!(r#""{T1}": [{bad}]"#))).unwrap_err().to_string();
        assert!(msg.contains("size") && msg.contains("expected 3 numbers, got 2"), "{msg}");

        let bad = box_json(T1, "").replace(r#""translation": [1, 2.5, 3]"#, r#""translation": [NaN, 2.5, 3]"#);
        assert!(parse(&file(&format!(r#""{T1}": [{bad}]"#))).unwrap_err().to_string().contains("translation"));

        let msg = parse(&file(&format!(r#""{T1}": [{}]"#, box_json(T2, "")))).unwrap_err().to_string();
        assert!(msg.contains("sample_token"), "{msg}");

        let bad = box_json(T1, "").replace("\"car\"", "\"van\"");
        assert!(parse(&file(&format!(r#""{T1}": [{bad}]"#))).unwrap_err().to_string().contains("detection_name"));

        assert!(matches!(parse(r#"{"meta": {}}"#), Err(EvalError::ResultsLayout(_))));
        assert!(matches!(parse(r#"{"results": {}}"#), Err(EvalError::ResultsLayout(_))));
        assert!(parse(r#"{"meta": {}, "results": []}"#).is_err());
    }

    #[test]
    fn results_reject_more_than_max_boxes_per_sample() {
        let boxes: Vec<String> = (0..3).map(|_| box_json(T1, "")).collect();
        let text = file(&format!(r#""{T1}": [{}]"#, boxes.join(",")));
        let err = parse_results(text.as_bytes(), 2, Path::new("r.json")).unwrap_err();
        assert!(err.to_string().contains("at most 2"), "{err}");
        assert!(parse_results(text.as_bytes(), 3, Path::new("r.json")).is_ok());
    }

    #[test]
    fn repeated_sample_key_keeps_first_position_and_last_value() {
        let text = file(&format!(r#""{T1}": [], "{T2}": [], "{T1}": [{}]"#, box_json(T1, "")));
        let sub = parse(&text).unwrap();
        assert_eq!(sub.results.sample_tokens().collect::<Vec<_>>(), vec![T1, T2]);
        assert_eq!(sub.results.get(T1).len(), 1);
    }

    #[test]
    fn swar_byte_test_finds_every_position() {
        for pos in 0..8 {
            let mut w = [b'7'; 8];
            w[pos] = b']';
            assert_ne!(has_byte(u64::from_le_bytes(w), b']'), 0);
            assert_eq!(has_byte(u64::from_le_bytes(w), b'['), 0);
        }
        // A file whose arrays span 8-byte words in every alignment.
        for pad in 0..9 {
            let text = file(&format!(r#""{T1}":{}[{}]"#, " ".repeat(pad), box_json(T1, "")));
            assert_eq!(parse(&text).unwrap().results.get(T1).len(), 1);
        }
    }

    #[test]
    fn repeated_results_object_keeps_the_last_one() {
        let text = format!(r#"{{"results": {{"{T2}": []}}, "meta": {{}}, "results": {{"{T1}": [{}]}}}}"#, box_json(T1, ""));
        let sub = parse(&text).unwrap();
        assert_eq!(sub.results.sample_tokens().collect::<Vec<_>>(), vec![T1]);
        // Many samples (several parse batches) come back in file order.
        let many: Vec<String> = (0..100).map(|i| format!("{i:032x}")).collect();
        let body: Vec<String> = many.iter().rev().map(|t| format!(r#""{t}": [{}]"#, box_json(t, ""))).collect();
        let sub = parse(&file(&body.join(", "))).unwrap();
        let want: Vec<&str> = many.iter().rev().map(|s| s.as_str()).collect();
        assert_eq!(sub.results.sample_tokens().collect::<Vec<_>>(), want);
    }

    #[test]
    fn split_selection_follows_predefined_and_custom_rules() {
        let mut r = EvalBoxes::new();
        r.add_boxes(T2, []);
        r.add_boxes(T1, []);
        let split = vec![T1.to_string(), T2.to_string()];
        // Predefined: file order kept.
        let p = select_split(r.clone(), &split, true).unwrap();
        assert_eq!(p.sample_tokens().collect::<Vec<_>>(), vec![T2, T1]);
        // Custom: split order.
        let c = select_split(r.clone(), &split, false).unwrap();
        assert_eq!(c.sample_tokens().collect::<Vec<_>>(), vec![T1, T2]);
        // Extra samples: an error for predefined splits, ignored for custom ones.
        let one = vec![T1.to_string()];
        assert!(matches!(select_split(r.clone(), &one, true), Err(EvalError::SampleMismatch { .. })));
        assert_eq!(select_split(r.clone(), &one, false).unwrap().samples.len(), 1);
        // Missing samples: an error for both.
        let three = vec![T1.to_string(), T2.to_string(), "a".repeat(32)];
        assert!(select_split(r.clone(), &three, true).is_err());
        let err = select_split(r, &three, false).unwrap_err();
        assert!(err.to_string().contains(&"a".repeat(32)));
    }
}
