//! Which variables train: the reference's bias tuning (model/ours/depth_prompt_main.py:94-102),
//! the prompt branch alone, or everything.
//!
//! The reference freezes every parameter of `backbone`, `neck` and `decode_head` whose name
//! does not contain `bias` and trains every other parameter of the model. Buffers (BatchNorm
//! running statistics, `num_batches_tracked`, Swin's `relative_position_index`) are never
//! trained; the BatchNorm statistics still move in train mode (main.py:224), so they are
//! neither trainable nor guaranteed unchanged: [`VarRole::Buffer`].

use candle_core::Var;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

// The key schema (foundation prefixes, buffer names) is shared with `convert-weights`.
pub use dprompt_schema::{is_buffer, is_foundation_key, FOUNDATION_PREFIXES};

/// What a variable does during fine-tuning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VarRole {
    /// Updated by the optimizer.
    Trainable,
    /// A parameter the optimizer never touches: bit-identical through training.
    Frozen,
    /// A buffer: not optimised, but BatchNorm statistics move in train mode.
    Buffer,
}

/// A rule choosing the trainable parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum TrainableSet {
    /// The reference: the whole prompt branch plus the foundation's parameters whose key
    /// contains `bias` (which includes Swin's `relative_position_bias_table`).
    #[default]
    Reference,
    /// The prompt branch only; the foundation is entirely frozen.
    PromptOnly,
    /// Every parameter.
    Everything,
}

impl TrainableSet {
    /// The role of `key` under this set, with the reference's `'bias' in key` rule.
    pub fn role(&self, key: &str) -> VarRole {
        self.role_with(key, &|k: &str| k.contains("bias"))
    }

    /// The role of `key`, with `bias_tuned` deciding which foundation keys train under
    /// [`TrainableSet::Reference`] (pass `|k| foundation.bias_tuned(k)`).
    pub fn role_with(&self, key: &str, bias_tuned: &dyn Fn(&str) -> bool) -> VarRole {
        if is_buffer(key) {
            return VarRole::Buffer;
        }
        let foundation = is_foundation_key(key);
        let trains = match self {
            TrainableSet::Everything => true,
            TrainableSet::PromptOnly => !foundation,
            TrainableSet::Reference => !foundation || bias_tuned(key),
        };
        if trains {
            VarRole::Trainable
        } else {
            VarRole::Frozen
        }
    }

    /// The trainable `(name, Var)` pairs of `varmap`, sorted by name.
    pub fn select(&self, varmap: &VarMap) -> Vec<(String, Var)> {
        self.select_with(varmap, &|k: &str| k.contains("bias"))
    }

    /// [`TrainableSet::select`] with a custom foundation rule (see [`TrainableSet::role_with`]).
    pub fn select_with(
        &self,
        varmap: &VarMap,
        bias_tuned: &dyn Fn(&str) -> bool,
    ) -> Vec<(String, Var)> {
        sorted_vars(varmap)
            .into_iter()
            .filter(|(k, _)| self.role_with(k, bias_tuned) == VarRole::Trainable)
            .collect()
    }

    /// A short stable name (stored in checkpoints).
    pub fn name(&self) -> &'static str {
        match self {
            TrainableSet::Reference => "reference",
            TrainableSet::PromptOnly => "prompt_only",
            TrainableSet::Everything => "everything",
        }
    }
}

/// Every `(name, Var)` of `varmap`, sorted by name.
pub(crate) fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = match varmap.data().lock() {
        Ok(d) => d,
        Err(poisoned) => poisoned.into_inner(),
    };
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_rule_on_official_names() {
        let s = TrainableSet::Reference;
        assert_eq!(s.role("conv1_dep.0.weight"), VarRole::Trainable);
        assert_eq!(s.role("conv2.0.bn1.running_mean"), VarRole::Buffer);
        assert_eq!(
            s.role("backbone.layers.0.blocks.0.attn.qkv.weight"),
            VarRole::Frozen
        );
        assert_eq!(
            s.role("backbone.layers.0.blocks.0.attn.qkv.bias"),
            VarRole::Trainable
        );
        assert_eq!(
            s.role("backbone.layers.0.blocks.0.attn.relative_position_bias_table"),
            VarRole::Trainable
        );
        assert_eq!(
            s.role("backbone.layers.0.blocks.0.attn.relative_position_index"),
            VarRole::Buffer
        );
        assert_eq!(
            TrainableSet::PromptOnly.role("neck.x.bias"),
            VarRole::Frozen
        );
        assert_eq!(
            TrainableSet::Everything.role("neck.x.weight"),
            VarRole::Trainable
        );
        assert_eq!(
            TrainableSet::Everything.role("dec2.bn.num_batches_tracked"),
            VarRole::Buffer
        );
    }
}
