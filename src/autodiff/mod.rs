//! Reverse mode. A `Tape` records every op applied to a tensor it watches; `backward` walks the
//! records in reverse, accumulating gradients when a tensor was used more than once. Ops on
//! untracked tensors record nothing and cost nothing in backward.
//!
//! An op records itself with [`record`], passing a `Backward` built right under its forward
//! (see `ops/unary.rs`). Saved tensors are `detach`ed, so the tape never owns itself.

use crate::tensor::Tensor;
use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// The gradient rule of one recorded op.
pub trait Backward: Send + Sync {
    /// Given d(loss)/d(output), returns d(loss)/d(input) for each recorded input, in order.
    /// `needs[i]` is false for inputs outside the tape; those entries may be `None`.
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>>;
    /// The op's name in error messages (default: the rule's type name).
    fn name(&self) -> &'static str {
        std::any::type_name::<Self>()
    }
}

/// `Some(f()?)` when the input's gradient is needed, else `None` (skipping the work).
pub fn grad_if(need: bool, f: impl FnOnce() -> Result<Tensor>) -> Result<Option<Tensor>> {
    need.then(f).transpose()
}

/// The gradient of an op whose output changes like its one input (dy/dx = 1): gy passes
/// through. `0` names the op.
pub struct PassThrough(pub &'static str);

impl Backward for PassThrough {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(gy.clone())])
    }
    fn name(&self) -> &'static str {
        self.0
    }
}

struct Entry {
    out: u64,
    inputs: Vec<Option<u64>>,
    op: Box<dyn Backward>,
}

#[derive(Default)]
struct TapeInner {
    entries: Vec<Entry>,
}

/// A recording of ops for reverse-mode differentiation. Cheap to clone.
#[derive(Clone, Default)]
pub struct Tape(Arc<Mutex<TapeInner>>);

/// Gradients by tensor identity.
#[derive(Default)]
pub struct Grads(HashMap<u64, Tensor>);

impl Grads {
    pub fn get(&self, t: &Tensor) -> Option<&Tensor> {
        self.0.get(&t.id())
    }
    pub fn len(&self) -> usize {
        self.0.len()
    }
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl Tape {
    pub fn new() -> Self {
        Self::default()
    }

    /// The same data as a leaf of this tape (a new identity; gradients are keyed by it).
    pub fn watch(&self, t: &Tensor) -> Tensor {
        let mut w = t.new_identity();
        w.tape = Some(self.clone());
        w
    }

    /// Number of recorded ops.
    pub fn len(&self) -> usize {
        self.0.lock().unwrap().entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forgets every record (start of the next training step).
    pub fn clear(&self) {
        self.0.lock().unwrap().entries.clear();
    }

    /// Gradients of a one-element `loss` with respect to every tracked tensor it depends on.
    pub fn backward(&self, loss: &Tensor) -> Result<Grads> {
        if loss.numel() != 1 {
            return Err(crate::Error::Shape {
                op: "Tape::backward",
                expected: "a one-element loss".into(),
                got: loss.dims().to_vec(),
            });
        }
        let seed = Tensor::full(loss.ctx(), loss.shape().clone(), 1.0)?;
        self.backward_with(loss, &seed)
    }

    /// Reverse pass seeded with d(loss)/d(`out`) = `seed` (same shape as `out`).
    pub fn backward_with(&self, out: &Tensor, seed: &Tensor) -> Result<Grads> {
        out.expect_shape("Tape::backward_with", seed.dims())?;
        let entries = std::mem::take(&mut self.0.lock().unwrap().entries);
        let mut grads: HashMap<u64, Tensor> = HashMap::new();
        grads.insert(out.id(), seed.detach());
        let result = (|| {
            for e in entries.iter().rev() {
                let Some(gy) = grads.get(&e.out).cloned() else { continue };
                let needs: Vec<bool> = e.inputs.iter().map(|i| i.is_some()).collect();
                let gx = e.op.backward(&gy, &needs)?;
                if gx.len() != e.inputs.len() {
                    return Err(crate::Error::invalid(
                        "Tape::backward",
                        format!("{} returned {} gradients for {} inputs", e.op.name(), gx.len(), e.inputs.len()),
                    ));
                }
                for (id, g) in e.inputs.iter().zip(gx) {
                    let (Some(id), Some(g)) = (id, g) else { continue };
                    match grads.remove(id) {
                        None => {
                            grads.insert(*id, g);
                        }
                        Some(prev) => {
                            // Accumulate into a fresh tensor: `prev` may alias a saved value.
                            let sum = crate::ops::axpy::add(&prev, &g)?;
                            grads.insert(*id, sum);
                        }
                    }
                }
            }
            Ok(())
        })();
        // Put the records back so a failed backward leaves the tape as it was.
        let mut inner = self.0.lock().unwrap();
        if result.is_err() {
            inner.entries = entries;
        }
        result.map(|_| Grads(grads))
    }
}

/// Records `out = op(inputs)` on the tape of the first tracked input, if any, and returns `out`
/// attached to that tape. `make` runs only when something is tracked.
pub fn record(inputs: &[&Tensor], out: Tensor, make: impl FnOnce() -> Box<dyn Backward>) -> Tensor {
    let Some(tape) = inputs.iter().find_map(|t| t.tape.clone()) else { return out };
    let ids = inputs.iter().map(|t| t.tape.as_ref().map(|_| t.id())).collect();
    let mut out = out;
    out.tape = Some(tape.clone());
    tape.0.lock().unwrap().entries.push(Entry { out: out.id(), inputs: ids, op: make() });
    out
}

/// Refuses tracked inputs that an op does not differentiate: without a backward for them it
/// would record nothing, and a trainer would get zero gradients without a message (candle's
/// `BackwardNotSupported`).
pub(crate) fn refuse_tracked(op: &'static str, inputs: &[&Tensor]) -> Result<()> {
    if inputs.iter().any(|t| t.is_tracked()) {
        return Err(Error::invalid(
            op,
            "this input is not differentiated by the op but is tracked by a tape; detach it \
             (Tensor::detach) to run the op outside the tape",
        ));
    }
    Ok(())
}
