//! Models through ONNX Runtime: the text tower that embeds queries (`text`, SigLIP-shaped)
//! and the image tower that extracts dense feature maps (`features`, RADIO-shaped), both
//! loaded from a directory (`model.onnx` plus a JSON spec) and the runtime from a path
//! (`onnx`). Nothing downloads at run time.

pub mod features;
pub mod onnx;
pub mod text;
