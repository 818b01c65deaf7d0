//! Building blocks shared by the foundation model and the prompt branch.

pub mod activation;
pub mod conv_bn;
pub mod fast_conv;
pub mod linear;
pub mod random_stream;
