//! JSON exactly as Python's `json` module writes it (the devkit's outputs), and the bare
//! `NaN` / `Infinity` literals Python's `json` reads.
//!
//! [`PyJson`] is a JSON tree whose floats print like Python's `repr(float)` (shortest
//! round-trip digits, `1e-05`, `1e+16`, `1.0`) and whose non-finite floats print as `NaN`,
//! `Infinity`, `-Infinity`; [`PyJson::dump`] with `indent = Some(2)` reproduces
//! `json.dump(obj, f, indent=2)` byte for byte (`ensure_ascii` escaping included).

use std::fmt::Write as _;

/// A JSON value with Python's int/float distinction and ordered object keys.
#[derive(Debug, Clone, PartialEq)]
pub enum PyJson {
    /// `null` (Python `None`).
    Null,
    /// `true` / `false`.
    Bool(bool),
    /// A Python int.
    Int(i64),
    /// A Python float (any f64, NaN and infinities included).
    Float(f64),
    /// A string.
    Str(String),
    /// A list.
    List(Vec<PyJson>),
    /// An object, keys in insertion order.
    Dict(Vec<(String, PyJson)>),
}

impl PyJson {
    /// A list of floats.
    pub fn floats(v: &[f64]) -> PyJson {
        PyJson::List(v.iter().map(|&x| PyJson::Float(x)).collect())
    }

    /// From a serde_json value (integers stay ints, other numbers become floats).
    pub fn from_serde(v: &serde_json::Value) -> PyJson {
        use serde_json::Value as V;
        match v {
            V::Null => PyJson::Null,
            V::Bool(b) => PyJson::Bool(*b),
            V::Number(n) => match n.as_i64() {
                Some(i) => PyJson::Int(i),
                None => PyJson::Float(n.as_f64().unwrap_or(f64::NAN)),
            },
            V::String(s) => PyJson::Str(s.clone()),
            V::Array(a) => PyJson::List(a.iter().map(PyJson::from_serde).collect()),
            V::Object(o) => {
                PyJson::Dict(o.iter().map(|(k, v)| (k.clone(), PyJson::from_serde(v))).collect())
            }
        }
    }

    /// Serialises like Python's `json.dumps(self, indent=indent)`; `indent = None` gives the
    /// compact form with `separators=(',', ':')`.
    pub fn dump(&self, indent: Option<usize>) -> String {
        let mut out = String::new();
        self.write(&mut out, indent, 0);
        out
    }

    fn write(&self, out: &mut String, indent: Option<usize>, level: usize) {
        match self {
            PyJson::Null => out.push_str("null"),
            PyJson::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
            PyJson::Int(i) => {
                let _ = write!(out, "{i}");
            }
            PyJson::Float(x) => push_py_float(out, *x),
            PyJson::Str(s) => push_py_str(out, s),
            PyJson::List(items) => {
                if items.is_empty() {
                    out.push_str("[]");
                    return;
                }
                out.push('[');
                for (i, item) in items.iter().enumerate() {
                    separator(out, indent, level + 1, i > 0);
                    item.write(out, indent, level + 1);
                }
                close(out, indent, level);
                out.push(']');
            }
            PyJson::Dict(items) => {
                if items.is_empty() {
                    out.push_str("{}");
                    return;
                }
                out.push('{');
                for (i, (k, v)) in items.iter().enumerate() {
                    separator(out, indent, level + 1, i > 0);
                    push_py_str(out, k);
                    out.push_str(if indent.is_some() { ": " } else { ":" });
                    v.write(out, indent, level + 1);
                }
                close(out, indent, level);
                out.push('}');
            }
        }
    }
}

fn separator(out: &mut String, indent: Option<usize>, level: usize, comma: bool) {
    if comma {
        out.push(',');
    }
    if let Some(n) = indent {
        out.push('\n');
        out.extend(std::iter::repeat_n(' ', n * level));
    }
}

fn close(out: &mut String, indent: Option<usize>, level: usize) {
    if let Some(n) = indent {
        out.push('\n');
        out.extend(std::iter::repeat_n(' ', n * level));
    }
}

/// Python's `repr(float)` (what `json.dumps` writes), with `NaN`, `Infinity`, `-Infinity`
/// for the non-finite values.
pub fn py_float_repr(x: f64) -> String {
    let mut s = String::new();
    push_py_float(&mut s, x);
    s
}

/// Appends [`py_float_repr`] of `x`.
pub fn push_py_float(out: &mut String, x: f64) {
    if x.is_nan() {
        out.push_str("NaN");
        return;
    }
    if x.is_infinite() {
        out.push_str(if x > 0.0 { "Infinity" } else { "-Infinity" });
        return;
    }
    // Rust's `{:e}` gives the shortest round-trip digits, as Python's repr does.
    let sci = format!("{x:e}");
    let (mantissa, exp) = match sci.split_once('e') {
        Some((m, e)) => (m, e.parse::<i32>().unwrap_or(0)),
        None => (sci.as_str(), 0),
    };
    let (neg, mantissa) = match mantissa.strip_prefix('-') {
        Some(m) => (true, m),
        None => (false, mantissa),
    };
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    let decpt = exp + 1; // value = 0.DIGITS x 10^decpt
    if neg {
        out.push('-');
    }
    if decpt <= -4 || decpt > 16 {
        out.push_str(&digits[..1]);
        if digits.len() > 1 {
            out.push('.');
            out.push_str(&digits[1..]);
        }
        let e = decpt - 1;
        let _ = write!(out, "e{}{:02}", if e < 0 { '-' } else { '+' }, e.abs());
    } else if decpt <= 0 {
        out.push_str("0.");
        out.extend(std::iter::repeat_n('0', (-decpt) as usize));
        out.push_str(&digits);
    } else {
        let d = decpt as usize;
        if d >= digits.len() {
            out.push_str(&digits);
            out.extend(std::iter::repeat_n('0', d - digits.len()));
            out.push_str(".0");
        } else {
            out.push_str(&digits[..d]);
            out.push('.');
            out.push_str(&digits[d..]);
        }
    }
}

/// Appends a JSON string as Python's `json.dumps` (ensure_ascii) writes it.
pub fn push_py_str(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '\u{8}' => out.push_str("\\b"),
            '\u{c}' => out.push_str("\\f"),
            ' '..='~' => out.push(c),
            _ => {
                let mut buf = [0u16; 2];
                for u in c.encode_utf16(&mut buf) {
                    let _ = write!(out, "\\u{:04x}", u);
                }
            }
        }
    }
    out.push('"');
}

/// The replacement of a bare non-finite literal by [`sanitize_non_finite`]: a JSON string that
/// [`PyFloat`] reads back as the non-finite value (a control character keeps it apart from any
/// string a real file holds in a number's place).
const NAN_STR: &str = "\"\\u0001NaN\"";
const INF_STR: &str = "\"\\u0001Infinity\"";
const NEG_INF_STR: &str = "\"\\u0001-Infinity\"";

/// Rewrites the bare literals `NaN`, `Infinity` and `-Infinity` outside strings (which
/// Python's `json` accepts and serde_json does not) into marker strings that [`PyFloat`]
/// decodes. Returns `None` when `bytes` holds none of them (nothing to copy).
pub fn sanitize_non_finite(bytes: &[u8]) -> Option<Vec<u8>> {
    let mut out: Option<Vec<u8>> = None;
    let mut last = 0usize;
    let mut i = 0usize;
    let n = bytes.len();
    while i < n {
        let b = bytes[i];
        if b == b'"' {
            // Skip the string.
            i += 1;
            while i < n {
                match bytes[i] {
                    b'\\' => i += 2,
                    b'"' => break,
                    _ => i += 1,
                }
            }
            i += 1;
            continue;
        }
        let rep: Option<(usize, &str)> = if b == b'N' && bytes[i..].starts_with(b"NaN") {
            Some((3, NAN_STR))
        } else if b == b'I' && bytes[i..].starts_with(b"Infinity") {
            Some((8, INF_STR))
        } else if b == b'-' && bytes[i..].starts_with(b"-Infinity") {
            Some((9, NEG_INF_STR))
        } else {
            None
        };
        if let Some((len, s)) = rep {
            let o = out.get_or_insert_with(|| Vec::with_capacity(n + n / 16));
            o.extend_from_slice(&bytes[last..i]);
            o.extend_from_slice(s.as_bytes());
            i += len;
            last = i;
        } else {
            i += 1;
        }
    }
    out.map(|mut o| {
        o.extend_from_slice(&bytes[last..]);
        o
    })
}

/// A JSON number as Python's `json` reads it: integers, floats, and (after
/// [`sanitize_non_finite`]) `NaN`, `Infinity`, `-Infinity`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PyFloat(pub f64);

impl<'de> serde::Deserialize<'de> for PyFloat {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<PyFloat, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = PyFloat;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<PyFloat, E> {
                Ok(PyFloat(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<PyFloat, E> {
                Ok(PyFloat(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<PyFloat, E> {
                Ok(PyFloat(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<PyFloat, E> {
                match v {
                    "\u{1}NaN" => Ok(PyFloat(f64::NAN)),
                    "\u{1}Infinity" => Ok(PyFloat(f64::INFINITY)),
                    "\u{1}-Infinity" => Ok(PyFloat(f64::NEG_INFINITY)),
                    _ => Err(E::invalid_type(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// Parses JSON that may hold Python's bare `NaN` / `Infinity` literals into a serde_json
/// value (non-finite numbers come back as the marker strings; use [`PyFloat`] to read them).
pub fn from_py_slice<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> serde_json::Result<T> {
    match sanitize_non_finite(bytes) {
        Some(clean) => serde_json::from_slice(&clean),
        None => serde_json::from_slice(bytes),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_repr_matches_python_repr() {
        let cases = [
            (0.5, "0.5"),
            (1.0, "1.0"),
            (0.0, "0.0"),
            (-0.0, "-0.0"),
            (1e-5, "1e-05"),
            (0.0001, "0.0001"),
            (1e16, "1e+16"),
            (1e15, "1000000000000000.0"),
            (123.456, "123.456"),
            (0.1 + 0.2, "0.30000000000000004"),
            (-2.5e-10, "-2.5e-10"),
            (1.2345e22, "1.2345e+22"),
            (f64::NAN, "NaN"),
            (f64::INFINITY, "Infinity"),
            (f64::NEG_INFINITY, "-Infinity"),
            (0.08606662159639042, "0.08606662159639042"),
        ];
        for (x, want) in cases {
            assert_eq!(py_float_repr(x), want, "{x:e}");
        }
    }

    #[test]
    fn dump_with_indent_matches_python_layout() {
        let v = PyJson::Dict(vec![
            ("a".into(), PyJson::Dict(vec![("0.5".into(), PyJson::Float(f64::NAN))])),
            ("b".into(), PyJson::floats(&[1.0, 2.5])),
            ("c".into(), PyJson::List(vec![])),
            ("d".into(), PyJson::Dict(vec![])),
            ("e".into(), PyJson::Str("é\"x".into())),
            ("f".into(), PyJson::Int(5)),
        ]);
        // json.dumps(..., indent=2) of the same Python object:
        let want = "{\n  \"a\": {\n    \"0.5\": NaN\n  },\n  \"b\": [\n    1.0,\n    2.5\n  ],\n  \
                    \"c\": [],\n  \"d\": {},\n  \"e\": \"\\u00e9\\\"x\",\n  \"f\": 5\n}";
        assert_eq!(v.dump(Some(2)), want);
        assert_eq!(
            PyJson::List(vec![PyJson::Float(1.0), PyJson::Null]).dump(None),
            "[1.0,null]"
        );
    }

    #[test]
    fn bare_non_finite_literals_are_read_outside_strings_only() {
        let text = br#"{"v": [NaN, Infinity, -Infinity, 1.5], "s": "NaN Infinity"}"#;
        #[derive(serde::Deserialize)]
        struct T {
            v: Vec<PyFloat>,
            s: String,
        }
        let t: T = from_py_slice(text).unwrap();
        assert!(t.v[0].0.is_nan());
        assert_eq!(t.v[1].0, f64::INFINITY);
        assert_eq!(t.v[2].0, f64::NEG_INFINITY);
        assert_eq!(t.v[3].0, 1.5);
        assert_eq!(t.s, "NaN Infinity");
        assert!(sanitize_non_finite(br#"{"a": [1, 2]}"#).is_none());
        // A string in a number's place is still an error.
        assert!(from_py_slice::<Vec<PyFloat>>(br#"["NaN"]"#).is_err());
    }
}
