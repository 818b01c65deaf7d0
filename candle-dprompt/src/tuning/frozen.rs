//! Frozen parameters as plain tensors: the model is built over a [`VarMap`] that holds every
//! parameter (so that weights and checkpoints save and load whole), but a parameter the
//! [`TrainableSet`] freezes reaches the model detached from its `Var`. A plain tensor tracks no
//! op, so the backward pass neither computes its gradient (a frozen conv or linear skips its
//! weight product) nor stores one (PyTorch's `requires_grad = False`). The detached tensor
//! shares the `Var`'s storage: a value loaded into the `Var` later (a checkpoint, `Var::set`)
//! is what the model reads.
//!
//! Buffers stay `Var`s: BatchNorm's running statistics are updated in place through them.

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use super::select::{TrainableSet, VarRole};

/// A `VarBuilder` backend over a [`VarMap`] (variables created on first request, as
/// `VarBuilder::from_varmap` does) that hands out frozen parameters detached.
#[derive(Clone)]
pub struct FrozenAware {
    varmap: VarMap,
    set: TrainableSet,
}

impl FrozenAware {
    /// Frozen under `set`: what [`TrainableSet::role`] calls [`VarRole::Frozen`].
    pub fn new(varmap: &VarMap, set: TrainableSet) -> Self {
        Self {
            varmap: varmap.clone(),
            set,
        }
    }

    /// A `VarBuilder` over this backend.
    pub fn var_builder(self, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self), dtype, dev.clone())
    }
}

/// `tensor` (a `Var`'s) as the model should hold it under `set`: detached when frozen.
pub fn as_model_tensor(set: TrainableSet, key: &str, tensor: Tensor) -> Tensor {
    match set.role(key) {
        VarRole::Frozen => tensor.detach(),
        VarRole::Trainable | VarRole::Buffer => tensor,
    }
}

impl SimpleBackend for FrozenAware {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let t = self.varmap.get(s, name, h, dtype, dev)?;
        Ok(as_model_tensor(self.set, name, t))
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        match data.get(name) {
            Some(v) => Ok(as_model_tensor(self.set, name, v.as_tensor().clone())),
            None => candle_core::bail!("{name}: not in the VarMap"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        data.contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frozen_parameters_are_plain_tensors_sharing_the_vars_storage() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = FrozenAware::new(&varmap, TrainableSet::Reference).var_builder(DType::F32, &dev);
        let frozen = vb.get_with_hints(3, "backbone.norm0.weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(3, "backbone.norm0.bias", Init::Const(0.0))?;
        let prompt = vb.get_with_hints(3, "conv1_dep.0.weight", Init::Const(0.5))?;
        let stat = vb.get_with_hints(3, "conv2.0.bn1.running_mean", Init::Const(0.0))?;
        assert!(!frozen.is_variable() && !frozen.track_op());
        assert!(bias.is_variable() && prompt.is_variable() && stat.is_variable());
        // Every key is in the map, as a Var; the frozen one shares its storage.
        assert_eq!(varmap.all_vars().len(), 4);
        let var = varmap
            .data()
            .lock()
            .expect("varmap")
            .get("backbone.norm0.weight")
            .cloned()
            .expect("var");
        var.set(&Tensor::new(&[4f32, 5., 6.], &dev)?)?;
        assert_eq!(frozen.to_vec1::<f32>()?, vec![4., 5., 6.]);
        let all = FrozenAware::new(&varmap, TrainableSet::Everything).var_builder(DType::F32, &dev);
        assert!(all
            .get_with_hints(3, "backbone.norm0.weight", Init::Const(1.0))?
            .is_variable());
        Ok(())
    }
}
