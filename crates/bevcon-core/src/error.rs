//! Errors of the core crate.

/// Errors of the core: tensor errors, layer errors, and contract violations between a family
/// and the core (wrong shapes, missing outputs), each saying what was expected.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    /// A candle error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of a shared layer.
    #[error(transparent)]
    Layer(#[from] bevcon_layers::LayerError),
    /// A tensor of the wrong shape, dtype or device.
    #[error("{what}: expected {expected}, got {got}")]
    Shape {
        /// Which tensor.
        what: String,
        /// The expected shape.
        expected: String,
        /// The actual shape.
        got: String,
    },
    /// A contract between a family and the core is not met.
    #[error("{0}")]
    Contract(String),
    /// A bad configuration value, naming the key.
    #[error("config key `{key}`: {message}")]
    Config {
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// Result alias of the core.
pub type Result<T, E = CoreError> = std::result::Result<T, E>;

/// Checks that `t` has exactly `dims` (use `usize::MAX` for "any") and names it otherwise.
pub fn expect_dims(t: &candle_core::Tensor, what: &str, dims: &[usize]) -> Result<()> {
    let got = t.dims();
    let ok = got.len() == dims.len() && got.iter().zip(dims).all(|(g, d)| *d == usize::MAX || g == d);
    if ok {
        Ok(())
    } else {
        let show = |d: &[usize]| {
            let parts: Vec<String> =
                d.iter().map(|x| if *x == usize::MAX { "_".to_string() } else { x.to_string() }).collect();
            format!("[{}]", parts.join(", "))
        };
        Err(CoreError::Shape { what: what.to_string(), expected: show(dims), got: show(got) })
    }
}
