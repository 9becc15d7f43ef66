//! A fast parser for one sample's list of boxes in the common, well-formed layout.
//!
//! It accepts exactly what the validating serde parser in [`crate::results`] accepts *and*
//! nothing unusual: on anything else (a string with escapes, a repeated key, `num_pts` or
//! `ego_translation`, a missing field, a NaN where none is allowed, a non-positive size, any
//! syntax error...) it returns `None` and the caller re-parses the sample with the serde
//! parser, which produces the value or the error message. Values are the same: numbers follow
//! the JSON grammar and are converted with Rust's correctly rounded `str::parse::<f64>` (as
//! Python's `float()` does), `NaN` / `Infinity` / `-Infinity` literals included.

use crate::boxes::{intern_attribute, DetectionBox};
use bevcon_data::boxes::DetectionClass;

struct P<'a> {
    b: &'a [u8],
    i: usize,
}

impl<'a> P<'a> {
    #[inline]
    fn ws(&mut self) {
        while let Some(&c) = self.b.get(self.i) {
            if c == b' ' || c == b'\n' || c == b'\r' || c == b'\t' {
                self.i += 1;
            } else {
                break;
            }
        }
    }

    #[inline]
    fn eat(&mut self, c: u8) -> Option<()> {
        self.ws();
        if self.b.get(self.i) == Some(&c) {
            self.i += 1;
            Some(())
        } else {
            None
        }
    }

    #[inline]
    fn peek_ws(&mut self) -> Option<u8> {
        self.ws();
        self.b.get(self.i).copied()
    }

    /// A string without escapes or control characters; returns its bytes.
    #[inline]
    fn string(&mut self) -> Option<&'a [u8]> {
        self.eat(b'"')?;
        let start = self.i;
        while let Some(&c) = self.b.get(self.i) {
            if c == b'"' {
                let s = &self.b[start..self.i];
                self.i += 1;
                return Some(s);
            }
            if c == b'\\' || c < 0x20 {
                return None;
            }
            self.i += 1;
        }
        None
    }

    /// A JSON number (strict grammar) or a bare NaN / Infinity / -Infinity.
    #[inline]
    fn number(&mut self) -> Option<f64> {
        self.ws();
        let rest = &self.b[self.i..];
        for (lit, v) in [(&b"NaN"[..], f64::NAN), (b"Infinity", f64::INFINITY), (b"-Infinity", f64::NEG_INFINITY)] {
            if rest.starts_with(lit) {
                self.i += lit.len();
                return Some(v);
            }
        }
        let start = self.i;
        let b = self.b;
        let digit = |i: usize| b.get(i).is_some_and(|c| c.is_ascii_digit());
        let mut i = self.i;
        if b.get(i) == Some(&b'-') {
            i += 1;
        }
        match b.get(i) {
            Some(b'0') => i += 1,
            Some(c) if c.is_ascii_digit() => {
                while digit(i) {
                    i += 1;
                }
            }
            _ => return None,
        }
        if b.get(i) == Some(&b'.') {
            i += 1;
            if !digit(i) {
                return None;
            }
            while digit(i) {
                i += 1;
            }
        }
        if matches!(b.get(i), Some(b'e') | Some(b'E')) {
            i += 1;
            if matches!(b.get(i), Some(b'+') | Some(b'-')) {
                i += 1;
            }
            if !digit(i) {
                return None;
            }
            while digit(i) {
                i += 1;
            }
        }
        self.i = i;
        // SAFETY: b[start..i] holds only ASCII digits, '-', '+', '.', 'e', 'E' (checked
        // above), hence valid UTF-8.
        let text = unsafe { std::str::from_utf8_unchecked(&b[start..i]) };
        text.parse::<f64>().ok()
    }

    fn floats<const N: usize>(&mut self) -> Option<[f64; N]> {
        self.eat(b'[')?;
        let mut out = [0.0; N];
        for (k, slot) in out.iter_mut().enumerate() {
            if k > 0 {
                self.eat(b',')?;
            }
            *slot = self.number()?;
        }
        self.eat(b']')?;
        Some(out)
    }

    /// Skips any JSON value (for fields the evaluation ignores).
    fn skip_value(&mut self) -> Option<()> {
        match self.peek_ws()? {
            b'"' => self.string().map(|_| ()),
            b'[' => {
                self.i += 1;
                if self.peek_ws()? == b']' {
                    self.i += 1;
                    return Some(());
                }
                loop {
                    self.skip_value()?;
                    match self.peek_ws()? {
                        b',' => self.i += 1,
                        b']' => {
                            self.i += 1;
                            return Some(());
                        }
                        _ => return None,
                    }
                }
            }
            b'{' => {
                self.i += 1;
                if self.peek_ws()? == b'}' {
                    self.i += 1;
                    return Some(());
                }
                loop {
                    self.string()?;
                    self.eat(b':')?;
                    self.skip_value()?;
                    match self.peek_ws()? {
                        b',' => self.i += 1,
                        b'}' => {
                            self.i += 1;
                            return Some(());
                        }
                        _ => return None,
                    }
                }
            }
            b't' if self.b[self.i..].starts_with(b"true") => {
                self.i += 4;
                Some(())
            }
            b'f' if self.b[self.i..].starts_with(b"false") => {
                self.i += 5;
                Some(())
            }
            b'n' if self.b[self.i..].starts_with(b"null") => {
                self.i += 4;
                Some(())
            }
            _ => self.number().map(|_| ()),
        }
    }

    fn detection_box(&mut self, token: &[u8]) -> Option<DetectionBox> {
        self.eat(b'{')?;
        let mut seen = 0u8;
        let mut b = DetectionBox::new(DetectionClass::Car, [0.0; 3], [0.0; 3], [0.0; 4]);
        if self.peek_ws()? == b'}' {
            return None; // missing fields: the slow path reports them
        }
        loop {
            let key = self.string()?;
            self.eat(b':')?;
            let bit = match key {
                b"sample_token" => {
                    if self.string()? != token {
                        return None;
                    }
                    1
                }
                b"translation" => {
                    b.translation = self.floats::<3>()?;
                    2
                }
                b"size" => {
                    b.size = self.floats::<3>()?;
                    4
                }
                b"rotation" => {
                    b.rotation = self.floats::<4>()?;
                    8
                }
                b"velocity" => {
                    b.velocity = self.floats::<2>()?;
                    16
                }
                b"detection_name" => {
                    b.detection_name = DetectionClass::from_name(std::str::from_utf8(self.string()?).ok()?)?;
                    32
                }
                b"detection_score" => {
                    b.detection_score = self.number()?;
                    64
                }
                b"attribute_name" => {
                    b.attribute_name = intern_attribute(std::str::from_utf8(self.string()?).ok()?)?;
                    128
                }
                b"num_pts" | b"ego_translation" => return None,
                _ => {
                    self.skip_value()?;
                    0
                }
            };
            if seen & bit != 0 {
                return None;
            }
            seen |= bit;
            match self.peek_ws()? {
                b',' => self.i += 1,
                b'}' => {
                    self.i += 1;
                    break;
                }
                _ => return None,
            }
        }
        let ok = seen == 0xff
            && !b.translation.iter().any(|x| x.is_nan())
            && !b.rotation.iter().any(|x| x.is_nan())
            && !b.detection_score.is_nan()
            && b.size.iter().all(|&x| x > 0.0); // also rejects NaN sizes
        ok.then_some(b)
    }
}

/// Parses `raw` (one sample's list of boxes) if it is well formed and valid; `None` means
/// "use the validating parser".
pub fn parse_sample(token: &str, raw: &[u8]) -> Option<Vec<DetectionBox>> {
    let mut p = P { b: raw, i: 0 };
    let mut out = Vec::new();
    p.eat(b'[')?;
    if p.peek_ws()? == b']' {
        p.i += 1;
    } else {
        loop {
            out.push(p.detection_box(token.as_bytes())?);
            match p.peek_ws()? {
                b',' => p.i += 1,
                b']' => {
                    p.i += 1;
                    break;
                }
                _ => return None,
            }
        }
    }
    p.ws();
    (p.i == raw.len()).then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: &str = "0123456789abcdef0123456789abcdef";

    fn one(extra: &str) -> String {
        format!(
            r#"[{{"sample_token": "{T}", "translation": [1, -2.5e1, 3.0], "size": [1.9, 4.6, 1.7],
               "rotation": [1, 0, 0, 0], "velocity": [NaN, -Infinity], "detection_name": "bus",
               "detection_score": 0.75, "attribute_name": ""{extra}}}]"#
        )
    }

    #[test]
    fn fast_parser_reads_well_formed_boxes_like_the_validating_parser() {
        let text = one(r#", "extra": {"a": [1, true, null, "x"]}"#);
        let fast = parse_sample(T, text.as_bytes()).unwrap();
        let sub = crate::results::parse_results(
            format!(r#"{{"meta": {{}}, "results": {{"{T}": {text}}}}}"#).as_bytes(),
            500,
            std::path::Path::new("r.json"),
        )
        .unwrap();
        let slow = sub.results.get(T);
        assert_eq!(fast.len(), 1);
        assert_eq!(fast[0].translation, [1.0, -25.0, 3.0]);
        assert_eq!(fast[0].translation, slow[0].translation);
        assert!(fast[0].velocity[0].is_nan() && fast[0].velocity[1] == f64::NEG_INFINITY);
        assert_eq!(fast[0].detection_name, DetectionClass::Bus);
        assert_eq!(parse_sample(T, b" [ ] "), Some(vec![]));
    }

    #[test]
    fn fast_parser_defers_anything_unusual() {
        // Escapes, optional fields, repeated keys, invalid numbers, a missing field, NaN
        // score, zero size, trailing garbage: all go to the validating parser.
        let cases = [
            one(r#", "num_pts": 3"#),
            one(r#", "ego_translation": [0, 0, 0]"#),
            one(r#", "detection_score": 0.5"#),
            one("").replace("0.75", "01"),
            one("").replace("0.75", "1."),
            one("").replace("0.75", "NaN"),
            one("").replace(r#""attribute_name": """#, r#""x": 1"#),
            one("").replace("[1.9, 4.6, 1.7]", "[0, 4.6, 1.7]"),
            one("").replace("\"bus\"", "\"b\\u0075s\""),
            one("").replace("\"bus\"", "\"van\""),
            one("") + " x",
        ];
        for c in &cases {
            assert_eq!(parse_sample(T, c.as_bytes()), None, "{c}");
        }
        assert!(parse_sample(T, one("").as_bytes()).is_some());
    }
}
