//! A training step that does not keep the foundation's autodiff graph: the foundation's
//! activations (at 228x304 about 40 % of a step's graph) are recomputed for its backward
//! instead of kept through the rest of the model's.
//!
//! candle keeps every op's inputs until the loss tensor is dropped, so a checkpointing op inside
//! one backward would still hold the whole graph at its peak. This step runs two backward
//! passes instead:
//!
//! 1. the foundation's forward; its outputs (depth, feature maps) become leaves and its graph
//!    is dropped;
//! 2. the rest of the model and the loss on those leaves, then its backward: the gradients of
//!    the prompt branch and of the leaves; the rest's graph is dropped;
//! 3. the foundation's forward again, with the same dropout seed and its BatchNorm running
//!    statistics restored to what they were before step 1 (so that they move once per step),
//!    then the backward of `sum_i <output_i, leaf gradient_i>`: the foundation's gradients.
//!
//! The forward values of both foundation passes are the same, bit for bit, so the gradients
//! equal the single graph's (`tests/tests/frozen_training.rs`). The price is one more
//! foundation forward per step.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;

use super::select::{is_buffer, is_foundation_key, sorted_vars};
use super::Result;
use crate::foundation::FoundationOutput;
use crate::model::{DepthPrompting, DepthPromptingOutput};

/// The loss of one micro-batch (a scalar) and the gradients of everything it depends on.
pub struct StepGradients {
    pub loss: Tensor,
    pub grads: GradStore,
}

/// One micro-batch's loss and gradients with the foundation recomputed (see the module
/// doc). `varmap` holds the model's variables (its foundation buffers are restored after the
/// recomputation); `dropout_seed` is what [`DepthPrompting::seed_dropout`] gets before each
/// foundation pass; `loss_of` computes the scalar loss from the model's output.
pub fn recomputed_step(
    model: &DepthPrompting,
    varmap: &VarMap,
    (rgb, dep): (&Tensor, &Tensor),
    train: bool,
    dropout_seed: u64,
    loss_of: &mut dyn FnMut(&DepthPromptingOutput) -> crate::Result<Tensor>,
) -> Result<StepGradients> {
    let buffers: Vec<(Var, Tensor)> = sorted_vars(varmap)
        .into_iter()
        .filter(|(k, _)| is_buffer(k) && is_foundation_key(k))
        .map(|(_, v)| {
            let saved = v.as_tensor().copy()?;
            Ok((v, saved))
        })
        .collect::<candle_core::Result<_>>()?;
    // 1 and 2: the rest of the model on the foundation's outputs as leaves.
    let mut leaves: Vec<Var> = Vec::new();
    let (loss, mut grads) = {
        let (out, _) = model.forward_with_foundation(
            rgb,
            dep,
            train,
            &mut |rgb, train| {
                model.seed_dropout(dropout_seed);
                let f = model.foundation.forward_t(rgb, train)?;
                let mut leaf = |t: &Tensor| -> candle_core::Result<Tensor> {
                    let v = Var::from_tensor(&t.detach())?;
                    let t = v.as_tensor().clone();
                    leaves.push(v);
                    Ok(t)
                };
                let o = FoundationOutput {
                    depth: leaf(&f.depth)?,
                    features: f
                        .features
                        .iter()
                        .map(&mut leaf)
                        .collect::<candle_core::Result<_>>()?,
                };
                // The first pass's graph goes now (only the leaves are kept).
                drop(f);
                Ok(o)
            },
            &mut |_| {},
        )?;
        let loss = loss_of(&out)?;
        drop(out);
        let grads = detached(loss.backward()?);
        (loss.detach(), grads)
    };
    let seeds: Vec<Option<Tensor>> = leaves.iter().map(|v| grads.remove(v.as_tensor())).collect();
    drop(leaves);
    if seeds.iter().all(Option::is_none) {
        return Ok(StepGradients { loss, grads });
    }
    // 3: the foundation again, its statistics as before step 1.
    let moved: Vec<Tensor> = buffers
        .iter()
        .map(|(v, _)| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?;
    for (v, saved) in &buffers {
        v.set(saved)?;
    }
    model.seed_dropout(dropout_seed);
    let f = model.foundation.forward_t(rgb, train)?;
    for ((v, _), m) in buffers.iter().zip(&moved) {
        v.set(m)?;
    }
    let outputs = std::iter::once(&f.depth).chain(&f.features);
    let mut surrogate: Option<Tensor> = None;
    for (o, g) in outputs.zip(&seeds) {
        if let Some(g) = g {
            let term = o.mul(g)?.sum_all()?;
            surrogate = Some(match surrogate {
                Some(s) => s.add(&term)?,
                None => term,
            });
        }
    }
    if let Some(s) = surrogate {
        drop(f);
        let g2 = detached(s.backward()?);
        drop(s);
        grads.extend(g2)?;
    }
    Ok(StepGradients { loss, grads })
}

/// `grads` with every gradient detached. candle detaches a node's gradient when it processes
/// the node, but a leaf's (a parameter's) accumulated gradient keeps the ops that formed it,
/// which reach back into the forward graph (e.g. through the activation mask read from a
/// conv's output): held in the store, it would keep that whole graph alive.
fn detached(mut grads: GradStore) -> GradStore {
    let ids: Vec<_> = grads.get_ids().copied().collect();
    for id in ids {
        if let Some(g) = grads.get_id(id).map(Tensor::detach) {
            grads.insert_id(id, g);
        }
    }
    grads
}
