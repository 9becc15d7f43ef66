//! nuScenes record tokens: 32 lowercase hex digits, stored as a `u128`.

use std::fmt;

/// A nuScenes record token (32 hex digits). Stored compactly; printed as 32 lowercase hex
/// digits. Non-hex tokens are rejected when a table is read, with the file and record named
/// (the one table with short tokens, `visibility`, is handled separately).
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct Token(pub u128);

impl Token {
    /// Parses 32 hex digits (either case). Returns `None` for anything else.
    pub fn parse(s: &str) -> Option<Token> {
        if s.len() != 32 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return None;
        }
        u128::from_str_radix(s, 16).ok().map(Token)
    }

    /// A deterministic token derived from a name (FNV-1a 128), for generated datasets.
    pub fn from_name(name: &str) -> Token {
        const OFFSET: u128 = 0x6c62272e07bb014262b821756295c58d;
        const PRIME: u128 = 0x0000000001000000000000000000013B;
        let mut h = OFFSET;
        for b in name.bytes() {
            h ^= b as u128;
            h = h.wrapping_mul(PRIME);
        }
        Token(h)
    }
}

impl fmt::Display for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Token({:032x})", self.0)
    }
}

impl serde::Serialize for Token {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            s.collect_str(self)
        } else {
            s.serialize_u128(self.0)
        }
    }
}

impl<'de> serde::Deserialize<'de> for Token {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Token, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Token;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a 32-digit hex nuScenes token")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Token, E> {
                Token::parse(v).ok_or_else(|| {
                    E::custom(format!("'{v}' is not a 32-digit hex nuScenes token"))
                })
            }
            fn visit_u128<E: serde::de::Error>(self, v: u128) -> Result<Token, E> {
                Ok(Token(v))
            }
        }
        if d.is_human_readable() {
            d.deserialize_str(V)
        } else {
            d.deserialize_u128(V)
        }
    }
}

/// A token field that may be empty (`prev`, `next`, ...): `""` reads as `None`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default)]
pub struct OptToken(pub Option<Token>);

impl<'de> serde::Deserialize<'de> for OptToken {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<OptToken, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = OptToken;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a 32-digit hex nuScenes token or an empty string")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<OptToken, E> {
                if v.is_empty() {
                    return Ok(OptToken(None));
                }
                Token::parse(v).map(|t| OptToken(Some(t))).ok_or_else(|| {
                    E::custom(format!("'{v}' is not a 32-digit hex nuScenes token"))
                })
            }
            fn visit_unit<E: serde::de::Error>(self) -> Result<OptToken, E> {
                Ok(OptToken(None))
            }
        }
        d.deserialize_any(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_round_trips_through_hex() {
        let s = "0123456789abcdef0123456789ABCDEF";
        let t = Token::parse(s).unwrap();
        assert_eq!(t.to_string(), s.to_lowercase());
        assert_eq!(Token::parse("abc"), None);
        assert_eq!(Token::parse("0123456789abcdef0123456789abcdeg"), None);
    }

    #[test]
    fn token_from_name_is_deterministic_and_distinct() {
        assert_eq!(Token::from_name("a"), Token::from_name("a"));
        assert_ne!(Token::from_name("a"), Token::from_name("b"));
    }

    #[test]
    fn opt_token_reads_empty_as_none() {
        let v: Vec<OptToken> =
            serde_json::from_str(r#"["", "0123456789abcdef0123456789abcdef"]"#).unwrap();
        assert_eq!(v[0].0, None);
        assert!(v[1].0.is_some());
        assert!(serde_json::from_str::<OptToken>(r#""xyz""#).is_err());
    }
}
