//! A model checkpoint holds what training changes and nothing else: the parameters that take gradients.
//! With `model.backbone = "openvla"` that is the LoRA adapters and ΔVLA's own modules, megabytes where the
//! whole model is 15–30 GB; with the from-scratch model it is everything but a frozen geometry encoder. The
//! frozen pretrained tensors are rebuilt from the manifest's weights when a checkpoint is loaded (the
//! checkpoint's `base_weights` fingerprint says which weights those were, `context.rs` checks it).
//!
//! Loading is strict: every trainable tensor of the freshly built model must be in the file (a checkpoint
//! of another configuration is refused by name), and every tensor in the file must land on a parameter of
//! the model (Burn refuses unused entries). Older checkpoints that also hold the frozen tensors still load.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param, ParamGroup, ParamId};
use burn::prelude::*;
use burn::store::ModuleRecord;

use crate::error::{Result, TrainError};

/// Collects the parameters that take gradients, by their path in the module (the names Burn's record
/// gives them).
#[derive(Default)]
struct Trainable {
    path: Vec<String>,
    found: BTreeMap<String, ParamId>,
    /// Scalars in the trainable parameters, and in all of them.
    trainable_scalars: usize,
    all_scalars: usize,
}

impl ModuleVisitor for Trainable {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let scalars = value.shape().num_elements();
        self.all_scalars += scalars;
        if value.is_require_grad() {
            self.found.insert(self.path.join("."), param.id);
            self.trainable_scalars += scalars;
        }
    }
}

/// The trainable parameters of `model` (which must live on an autodiff device, where "trainable" is
/// visible): path → id.
fn trainable<M: Module>(model: &M) -> BTreeMap<String, ParamId> {
    let mut visitor = Trainable::default();
    model.visit(&mut visitor);
    visitor.found
}

/// (trainable, all) parameter counts of `model` (on an autodiff device), for the log.
pub(crate) fn parameter_counts<M: Module>(model: &M) -> (usize, usize) {
    let mut visitor = Trainable::default();
    model.visit(&mut visitor);
    (visitor.trainable_scalars, visitor.all_scalars)
}

/// Writes the trainable parameters of `model` (on an autodiff device) to `path`; returns how many.
pub(crate) fn save<M: Module>(model: &M, path: &Path) -> Result<usize> {
    let ids: Vec<ParamId> = trainable(model).into_values().collect();
    let count = ids.len();
    model
        .clone()
        .into_record_group(ParamGroup::from_ids(ids))
        .save(path)
        .map_err(|e| TrainError::shards(path, format!("cannot save checkpoint: {e}")))?;
    Ok(count)
}

/// The tensor names a checkpoint file holds.
fn names_in(path: &Path) -> Result<BTreeSet<String>> {
    let reader = burn_pack::Reader::from_file(path)
        .map_err(|e| TrainError::shards(path, format!("cannot read checkpoint: {e}")))?;
    Ok(reader
        .tensor_names()
        .into_iter()
        .map(str::to_string)
        .collect())
}

/// Applies the checkpoint at `path` to `fresh`, a model built as the one that was saved (frozen parts
/// from the same pretrained weights). A model on a plain device is moved to its autodiff device for the
/// check and returned plain (`valid()`), as `train serve` uses it.
pub(crate) fn load<M: Module>(fresh: M, path: &Path) -> Result<M> {
    let plain = fresh
        .devices()
        .first()
        .filter(|d| !d.is_autodiff())
        .cloned();
    let model = match &plain {
        Some(device) => fresh.fork(&device.clone().autodiff()),
        None => fresh,
    };
    let names = names_in(path)?;
    let missing: Vec<String> = trainable(&model)
        .into_keys()
        .filter(|name| !names.contains(name))
        .collect();
    if let Some(first) = missing.first() {
        return Err(TrainError::shards(
            path,
            format!(
                "the checkpoint lacks {} trainable tensor(s) of this model (first: {first}); it was written by another model configuration",
                missing.len()
            ),
        ));
    }
    let record = ModuleRecord::load(path)
        .map_err(|e| TrainError::shards(path, format!("cannot read checkpoint: {e}")))?
        .allow_partial(true);
    let loaded = model
        .try_load_record(record)
        .map_err(|e| TrainError::shards(path, format!("cannot load checkpoint: {e}")))?;
    Ok(match plain {
        Some(_) => loaded.valid(),
        None => loaded,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    #[derive(Module, Debug)]
    struct Tiny {
        frozen: Linear,
        trained: Linear,
    }

    fn tiny(device: &Device) -> Tiny {
        Tiny {
            frozen: LinearConfig::new(3, 4).init(device).no_grad(),
            trained: LinearConfig::new(4, 2).init(device),
        }
    }

    fn values(linear: &Linear) -> Vec<f32> {
        linear.weight.val().into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn only_trainable_tensors_are_written_and_a_fresh_model_takes_them_back() {
        let dir = std::env::temp_dir().join(format!("deltavla-trainable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.bpk");
        let device = Device::flex().autodiff();
        device.seed(1);
        let saved = tiny(&device);
        assert_eq!(save(&saved, &path).unwrap(), 2);
        let names = names_in(&path).unwrap();
        assert_eq!(
            names,
            ["trained.bias", "trained.weight"]
                .map(String::from)
                .into_iter()
                .collect()
        );
        // Another seed: the loaded model has the saved trainable values and keeps its own frozen ones.
        device.seed(2);
        let fresh = tiny(&device);
        let frozen_before = values(&fresh.frozen);
        let loaded = load(fresh, &path).unwrap();
        assert_eq!(values(&loaded.trained), values(&saved.trained));
        assert_eq!(values(&loaded.frozen), frozen_before);
        assert_ne!(values(&loaded.frozen), values(&saved.frozen));
        assert_eq!(loaded.trained.weight.id, saved.trained.weight.id);
        // On a plain device (train serve) it loads the same and comes back plain.
        let plain = load(tiny(&Device::flex()), &path).unwrap();
        assert_eq!(values(&plain.trained), values(&saved.trained));
        assert!(!plain.trained.weight.val().device().is_autodiff());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_checkpoint_missing_a_trainable_tensor_or_holding_a_foreign_one_is_refused() {
        let dir = std::env::temp_dir().join(format!("deltavla-partial-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.bpk");
        let device = Device::flex().autodiff();
        // Written by a model whose `trained` layer was frozen: the fresh model's trainable layer is absent.
        let other = Tiny {
            frozen: LinearConfig::new(3, 4).init(&device),
            trained: LinearConfig::new(4, 2).init(&device).no_grad(),
        };
        save(&other, &path).unwrap();
        let err = load(tiny(&device), &path).unwrap_err().to_string();
        assert!(err.contains("lacks 2 trainable tensor(s)"), "{err}");
        assert!(err.contains("model.bpk"), "{err}");
        // A file holding a tensor of a different module: the unused entry is refused.
        #[derive(Module, Debug)]
        struct Wider {
            frozen: Linear,
            trained: Linear,
            extra: Linear,
        }
        let wider = Wider {
            frozen: LinearConfig::new(3, 4).init(&device).no_grad(),
            trained: LinearConfig::new(4, 2).init(&device),
            extra: LinearConfig::new(2, 2).init(&device),
        };
        save(&wider, &path).unwrap();
        assert!(load(tiny(&device), &path).is_err());
        // Not a checkpoint at all.
        std::fs::write(&path, b"not burnpack").unwrap();
        assert!(load(tiny(&device), &path).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
