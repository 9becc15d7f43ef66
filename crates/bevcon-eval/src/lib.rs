//! bevcon-eval
