//! The runtime's processes. Each binary is a thin `main` over a `run` function here, so tests
//! can call the same code.
