//! The attention kernels of the Swin backbone: the fused window attention (`window`) and the
//! softmax rows it and `ops::softmax` use (`softmax`).

pub(crate) mod softmax;
pub(crate) mod window;
