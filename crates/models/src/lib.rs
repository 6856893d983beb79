//! Models through ONNX Runtime: the text tower that embeds queries (`text`, SigLIP-shaped),
//! the image tower that extracts dense feature maps (`features`, RADIO-shaped) and the
//! depth tower that predicts monocular depth for reconstruction (`depth`, Depth Anything
//! V2-shaped), each loaded from a directory (an ONNX graph plus a JSON spec) and the
//! runtime from a path (`onnx`). Nothing downloads at run time.

pub mod depth;
pub mod features;
pub mod onnx;
pub mod text;
