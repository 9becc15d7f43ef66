//! The BEVFormer family.
