//! The training input pipeline: camera rigs, augmentation, contrastive pairs, the parallel
//! loader, and sample rendering.
