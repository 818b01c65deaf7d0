//! A training step that does not keep the autodiff graph of the foundation, and optionally of
//! the prompt encoder ([`Recomputed`]): their activations (at 228x304 most of a step's graph)
//! are recomputed for the backward, one segment at a time
//! ([`crate::foundation::Foundation::forward_segment`]: for DepthFormer the stem, each Swin
//! stage, three parts of the neck, the head; [`crate::prompt::PromptEncoder::forward_segment`]:
//! each of its convs and BasicBlocks), instead of kept through the rest of the model's.
//!
//! candle keeps every op's inputs until the loss tensor is dropped, so a checkpointing op inside
//! one backward would still hold the whole graph at its peak. This step runs one backward pass
//! per segment and one for the rest instead:
//!
//! 1. the foundation's (and the encoder's) forward, segment by segment: only what each segment
//!    hands on (its carry, a few maps) is kept, each segment's graph is dropped as soon as it
//!    is done;
//! 2. the rest of the model (prompt encoder or decoder, propagation) and the loss on their
//!    outputs as leaves, then its backward: the rest's gradients and those of the leaves; the
//!    rest's graph is dropped;
//! 3. for the encoder (when recomputed), then the foundation, from the last segment to the
//!    first: the segment again on its input carry as leaves, with the same dropout seed and
//!    the BatchNorm running statistics as they were before step 1 (so that they move once per
//!    step), then the backward of `sum_i <output_i, output gradient_i>`: the segment's
//!    parameter gradients and the gradients of its inputs, which the segment before it takes.
//!
//! The forward values of both passes are the same, bit for bit, so the gradients equal the
//! single graph's (`tests/tests/frozen_training.rs`): bit for bit with the foundation alone
//! recomputed, up to the order of a few sums with the encoder too (see [`Recomputed`]). The
//! price is one more forward of the recomputed parts per step; the peak holds the graph of one
//! segment, not of the whole part.

use std::collections::HashSet;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, TensorId, Var};
use candle_nn::VarMap;

use super::select::{is_buffer, sorted_vars};
use super::Result;
use crate::foundation::FoundationOutput;
use crate::model::{DepthPrompting, DepthPromptingOutput, Parts};
use crate::ops::constant::dot_constant;
use crate::prompt::EncoderFeatures;

/// Which parts [`recomputed_step`] recomputes for the backward.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recomputed {
    /// The foundation; the prompt encoder's graph is kept with the rest's. Its gradients are
    /// the single graph's bit for bit.
    Foundation,
    /// The foundation and the prompt encoder: the least memory. Equal to the single graph's
    /// gradients up to rounding: a map that several segments read (an encoder map read by the
    /// next block and by the decoder) sums its gradient's contributions in another order.
    FoundationAndEncoder,
}

/// The loss of one micro-batch (a scalar) and the gradients of everything it depends on.
pub struct StepGradients {
    pub loss: Tensor,
    pub grads: GradStore,
}

/// `run(i, carry)`: segment `i` on its carry.
type SegmentFn<'a> = dyn Fn(usize, &[Tensor]) -> candle_core::Result<Vec<Tensor>> + 'a;

/// A part of the forward cut into segments: `run(i, carry)` is segment `i` on the carry of
/// the segments before it (empty for the first).
struct Chain<'a> {
    segments: usize,
    run: &'a SegmentFn<'a>,
    /// The model's variables: the only gradients a backward's store keeps (see [`kept`]).
    variables: &'a HashSet<TensorId>,
}

/// What the forward of a [`Chain`] kept: each segment's input carry (values only) and the
/// leaves its last output became.
#[derive(Default)]
struct Kept {
    carries: Vec<Vec<Tensor>>,
    leaves: Vec<Var>,
}

impl Chain<'_> {
    /// The forward, segment by segment, each segment's graph dropped once it is done; the last
    /// output becomes leaves (returned as tensors for the rest of the model).
    fn forward(&self, kept: &mut Kept) -> candle_core::Result<Vec<Tensor>> {
        let mut carry: Vec<Tensor> = Vec::new();
        for i in 0..self.segments {
            let next = (self.run)(i, &carry)?;
            // Only the values go on: this segment's graph is dropped here.
            let values = next.iter().map(Tensor::detach).collect();
            kept.carries.push(std::mem::replace(&mut carry, values));
        }
        kept.leaves = carry
            .iter()
            .map(Var::from_tensor)
            .collect::<candle_core::Result<_>>()?;
        Ok(kept.leaves.iter().map(|v| v.as_tensor().clone()).collect())
    }

    /// The backward, last segment first, from the gradients `grads` holds for the leaves:
    /// each segment recomputed on its carry, its parameter gradients added to `grads`.
    fn backward(&self, state: Kept, grads: &mut GradStore) -> Result<()> {
        let Kept { carries, leaves } = state;
        let mut seeds: Vec<Option<Tensor>> =
            leaves.iter().map(|v| grads.remove(v.as_tensor())).collect();
        drop(leaves);
        for (i, carry) in carries.into_iter().enumerate().rev() {
            if seeds.iter().all(Option::is_none) {
                break;
            }
            let inputs: Vec<Var> = carry
                .iter()
                .map(Var::from_tensor)
                .collect::<candle_core::Result<_>>()?;
            drop(carry);
            let inputs_t: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
            let outputs = (self.run)(i, &inputs_t)?;
            let surrogate = surrogate_of(&outputs, &seeds)?;
            drop(outputs);
            let Some(s) = surrogate else {
                break;
            };
            let wanted = inputs.iter().map(|v| v.as_tensor().id());
            let mut g = kept(s.backward()?, self.variables, wanted);
            drop(s);
            seeds = inputs.iter().map(|v| g.remove(v.as_tensor())).collect();
            grads.extend(g)?;
        }
        Ok(())
    }
}

/// One micro-batch's loss and gradients with the foundation, and the prompt encoder if `parts`
/// says so, recomputed (see the module doc). `varmap` holds the model's variables (its
/// BatchNorm buffers are restored after the recomputation); `dropout_seed` is what
/// [`DepthPrompting::seed_dropout`] gets before each segment; `loss_of` computes the scalar
/// loss from the model's output. `between_passes` is called after the forward and after the
/// rest's backward, where the memory the pass before freed can go back to the OS before the
/// next one allocates its own (the `dprompt` binary's allocator keeps freed memory: returned
/// there at 240x1216, the peak went from 7.4-8.1 to 7.1-7.2 GB); `&mut || {}` for nothing.
// Each argument is its own input of the step (model, variables, frame, mode, seed, parts,
// the two callbacks); a struct of them would only be unpacked again here.
#[allow(clippy::too_many_arguments)]
pub fn recomputed_step(
    model: &DepthPrompting,
    varmap: &VarMap,
    (rgb, dep): (&Tensor, &Tensor),
    train: bool,
    dropout_seed: u64,
    parts: Recomputed,
    loss_of: &mut dyn FnMut(&DepthPromptingOutput) -> crate::Result<Tensor>,
    between_passes: &mut dyn FnMut(),
) -> Result<StepGradients> {
    let buffers: Vec<(Var, Tensor)> = sorted_vars(varmap)
        .into_iter()
        .filter(|(k, _)| is_buffer(k))
        .map(|(_, v)| {
            let saved = v.as_tensor().copy()?;
            Ok((v, saved))
        })
        .collect::<candle_core::Result<_>>()?;
    let variables: HashSet<TensorId> = sorted_vars(varmap)
        .iter()
        .map(|(_, v)| v.as_tensor().id())
        .collect();
    let foundation = &*model.foundation;
    let run_foundation = |i: usize, carry: &[Tensor]| {
        // Each stream is drawn within one segment: reseeded, the segment redraws its masks.
        model.seed_dropout(dropout_seed);
        foundation.forward_segment(i, rgb, carry, train)
    };
    let foundation_chain = Chain {
        segments: foundation.segment_count(),
        run: &run_foundation,
        variables: &variables,
    };
    let encoder = &model.prompt.encoder;
    // The encoder runs on the sparse depth as the model hands it over (in the compute dtype).
    let dep_seen: std::cell::OnceCell<Tensor> = std::cell::OnceCell::new();
    let run_encoder = |i: usize, carry: &[Tensor]| match dep_seen.get() {
        Some(d) => encoder.forward_segment(i, d, carry, train),
        None => candle_core::bail!("recompute: the encoder ran before the model gave it a depth"),
    };
    let encoder_chain = Chain {
        segments: encoder.segment_count(),
        run: &run_encoder,
        variables: &variables,
    };
    // 1 and 2: the rest of the model on the outputs of both chains as leaves.
    let (mut kept_f, mut kept_e) = (Kept::default(), Kept::default());
    let (loss, mut grads) = {
        let given =
            Parts {
                foundation: &mut |_, _| {
                    FoundationOutput::from_carry(foundation_chain.forward(&mut kept_f)?)
                },
                encoder: &mut |d, train| {
                    if parts == Recomputed::Foundation {
                        return encoder.forward_t(d, train);
                    }
                    let _ = dep_seen.set(d.clone());
                    let fe: [Tensor; 7] = encoder_chain.forward(&mut kept_e)?.try_into().map_err(
                        |v: Vec<Tensor>| {
                            candle_core::Error::Msg(format!(
                                "recompute: the encoder gave {} maps",
                                v.len()
                            ))
                        },
                    )?;
                    Ok(EncoderFeatures { fe })
                },
            };
        let (out, _) = model.forward_with(rgb, dep, train, given, &mut |_| {})?;
        let loss = loss_of(&out)?;
        drop(out);
        between_passes();
        let leaves = kept_f.leaves.iter().chain(&kept_e.leaves);
        let grads = kept(
            loss.backward()?,
            &variables,
            leaves.map(|v| v.as_tensor().id()),
        );
        (loss.detach(), grads)
    };
    between_passes();
    // 3: both chains again, last segment first, the statistics as before step 1.
    let moved: Vec<Tensor> = buffers
        .iter()
        .map(|(v, _)| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?;
    for (v, saved) in &buffers {
        v.set(saved)?;
    }
    encoder_chain.backward(kept_e, &mut grads)?;
    foundation_chain.backward(kept_f, &mut grads)?;
    for ((v, _), m) in buffers.iter().zip(&moved) {
        v.set(m)?;
    }
    Ok(StepGradients { loss, grads })
}

/// `sum_i <outputs_i, seeds_i>` over the outputs with a gradient (`None` when none has one or
/// none depends on anything trained): its backward gives each input the gradient the chain
/// rule assigns it.
fn surrogate_of(
    outputs: &[Tensor],
    seeds: &[Option<Tensor>],
) -> candle_core::Result<Option<Tensor>> {
    if outputs.len() != seeds.len() {
        candle_core::bail!(
            "recompute: the segment returned {} tensors, {} were carried on",
            outputs.len(),
            seeds.len()
        )
    }
    let mut surrogate: Option<Tensor> = None;
    for (o, g) in outputs.iter().zip(seeds) {
        if let (Some(g), true) = (g, o.track_op()) {
            // The seed is a constant: candle's `mul` would also give it a gradient, as large
            // as the output, held to the end of the segment's backward; and one node keeps no
            // products for the backward.
            let term = dot_constant(o, g)?;
            surrogate = Some(match surrogate {
                Some(s) => s.add(&term)?,
                None => term,
            });
        }
    }
    Ok(surrogate)
}

/// The gradients of `variables` and `wanted` in `grads`, detached. A backward's store holds
/// more: candle gives every operand of its binary ops a gradient, constants included (dropout
/// masks, positional encodings, frozen weights), and nothing removes those; at 228x304 they
/// were as large as the parameters' own. And candle detaches a node's gradient when it
/// processes the node, but a leaf's (a parameter's) accumulated gradient keeps the ops that
/// formed it, which reach back into the forward graph (e.g. through the activation mask read
/// from a conv's output): held in the store, it would keep that whole graph alive.
fn kept(
    grads: GradStore,
    variables: &HashSet<TensorId>,
    wanted: impl Iterator<Item = TensorId>,
) -> GradStore {
    let mut out = GradStore::default();
    for id in variables.iter().copied().chain(wanted) {
        if let Some(g) = grads.get_id(id) {
            out.insert_id(id, g.detach());
        }
    }
    out
}
