//! bevcon-synth
