//! LoRA (Hu et al. 2021) on the pretrained backbone's linear layers, as PEFT applies it with
//! `target_modules="all-linear"`: each adapted `nn.Linear` computes `x Wᵀ + b + (α/r) · (x Aᵀ) Bᵀ` with
//! `A: [r, in]` drawn from N(0, 1/r) (PEFT's `init_lora_weights="gaussian"`, OpenVLA's choice) and
//! `B: [out, r]` zero, so the adapted model equals the base model exactly until B is trained. The base
//! weight and bias are frozen (no gradient) once an adapter is attached.
//!
//! Adapter tensors are named as PEFT names them under the module's checkpoint key:
//! `<key>.lora_A.weight` `[r, in]` and `<key>.lora_B.weight` `[out, r]`.

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::{DType, FloatDType};

use crate::layers::Linear;
use crate::weights::WeightSource;

/// Rank, scale and the seed of A's initialisation.
#[derive(Debug, Clone, PartialEq)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f64,
    pub seed: u64,
}

impl LoraConfig {
    /// The paper's setting for ΔVLA on OpenVLA-7B: r = 32, α = 64 (OpenVLA's own fine-tuning script
    /// uses α = min(r, 16)).
    pub fn paper() -> LoraConfig {
        LoraConfig {
            rank: 32,
            alpha: 64.0,
            seed: 0,
        }
    }

    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }
}

/// Attaches a fresh adapter to each of `linears` (the caller has frozen the rest of its model).
pub(crate) fn attach_all(linears: Vec<&mut AdaptedLinear>, cfg: &LoraConfig) {
    for linear in linears {
        linear.attach(cfg);
    }
}

/// The low-rank update of one linear layer, stored transposed for the forward pass.
#[derive(Module, Debug)]
pub struct LoraAdapter {
    /// Aᵀ: `[in, r]`.
    a_t: Param<Tensor<2>>,
    /// Bᵀ: `[r, out]`.
    b_t: Param<Tensor<2>>,
    scale: f64,
}

/// An `nn.Linear` under its checkpoint key, optionally carrying a LoRA adapter.
#[derive(Module, Debug)]
pub struct AdaptedLinear {
    base: Linear,
    adapter: Option<LoraAdapter>,
    key: String,
}

impl AdaptedLinear {
    pub fn load(
        ws: &mut WeightSource,
        key: &str,
        inputs: usize,
        outputs: usize,
        bias: bool,
    ) -> AdaptedLinear {
        AdaptedLinear {
            base: Linear::load(ws, key, inputs, outputs, bias),
            adapter: None,
            key: key.to_string(),
        }
    }

    /// A new, trainable, unadapted layer keyed `key` with this one's base values (an expert initialised
    /// from a pretrained layer).
    pub fn copied(&self, key: &str) -> AdaptedLinear {
        AdaptedLinear {
            base: self.base.copied(),
            adapter: None,
            key: key.to_string(),
        }
    }

    /// The checkpoint key of the layer (`language_model.model.layers.0.self_attn.q_proj`).
    pub fn key(&self) -> &str {
        &self.key
    }

    /// `[in, out]` features.
    pub fn input_output(&self) -> [usize; 2] {
        self.base.weight_t().dims()
    }

    pub fn device(&self) -> Device {
        self.base.weight_t().device()
    }

    pub fn adapter(&self) -> Option<&LoraAdapter> {
        self.adapter.as_ref()
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match &self.adapter {
            None => self.base.forward(x),
            Some(adapter) => self.base.forward(x.clone()) + adapter.forward(x),
        }
    }

    /// Stores the (frozen) base weight and bias as `dtype`; the adapter stays f32.
    pub fn store_base_as(&mut self, dtype: FloatDType) {
        self.base = self.base.clone().stored_as(dtype);
    }

    /// The dtype the base weight is stored in.
    pub fn base_dtype(&self) -> DType {
        self.base.stored_dtype()
    }

    /// Attaches a fresh adapter (A seeded from `cfg.seed` and this layer's key, B zero) and freezes the
    /// base weights.
    pub fn attach(&mut self, cfg: &LoraConfig) {
        let [inputs, outputs] = self.base.weight_t().dims();
        let device = self.base.weight_t().device();
        let std = 1.0 / cfg.rank as f64;
        // Built in PEFT's layouts (A `[r, in]`, B `[out, r]`) and transposed, exactly as
        // `set_adapter` stores adapters read from a file, so a saved and re-read model computes the same
        // bits (a matmul's summation order follows its operands' layouts).
        let a = gaussian(cfg.rank * inputs, std, stream_seed(cfg.seed, &self.key));
        let a = Tensor::<2>::from_data(TensorData::new(a, [cfg.rank, inputs]), &device);
        let adapter = LoraAdapter {
            a_t: Param::from_tensor(a.transpose()),
            b_t: Param::from_tensor(Tensor::<2>::zeros([outputs, cfg.rank], &device).transpose()),
            scale: cfg.scale(),
        };
        self.adapter = Some(adapter);
        self.base = self.base.clone().frozen();
    }

    /// Replaces the adapter's tensors by `a` (`[r, in]`) and `b` (`[out, r]`), PEFT's layouts.
    pub fn set_adapter(&mut self, a: Tensor<2>, b: Tensor<2>, scale: f64) {
        self.adapter = Some(LoraAdapter {
            a_t: Param::from_tensor(a.transpose()),
            b_t: Param::from_tensor(b.transpose()),
            scale,
        });
        self.base = self.base.clone().frozen();
    }

    /// The weight `[out, in]` with the adapter folded in: `W + (α/r) · B A` (the base weight alone without
    /// an adapter).
    pub fn merged_weight(&self) -> Tensor<2> {
        let w_t = crate::layers::as_float(self.base.weight_t(), FloatDType::F32);
        let merged_t = match &self.adapter {
            None => w_t,
            Some(a) => w_t + a.a_t.val().matmul(a.b_t.val()).mul_scalar(a.scale),
        };
        merged_t.transpose()
    }
}

impl LoraAdapter {
    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dims = x.dims();
        let [inputs, rank] = self.a_t.val().dims();
        let outputs = self.b_t.val().dims()[1];
        let rows = dims[..D - 1].iter().product::<usize>();
        let mut out_dims = dims;
        out_dims[D - 1] = outputs;
        debug_assert_eq!(rank, self.b_t.val().dims()[0]);
        x.reshape([rows, inputs])
            .matmul(self.a_t.val())
            .matmul(self.b_t.val())
            .mul_scalar(self.scale)
            .reshape(out_dims)
    }

    /// A `[r, in]` and B `[out, r]`, PEFT's layouts.
    pub fn tensors(&self) -> (Tensor<2>, Tensor<2>) {
        (self.a_t.val().transpose(), self.b_t.val().transpose())
    }

    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The parameter ids of A and B (to tell adapter gradients from base ones).
    pub fn param_ids(&self) -> [burn::module::ParamId; 2] {
        [self.a_t.id, self.b_t.id]
    }
}

/// A per-layer seed: the run's seed mixed with an FNV-1a hash of the layer's key, so adapters do not
/// depend on the order layers are built in.
fn stream_seed(seed: u64, key: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in key.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// `n` draws from N(0, std²): splitmix64 uniforms through Box–Muller, in f64, identical on every machine.
pub(crate) fn gaussian(n: usize, std: f64, seed: u64) -> Vec<f32> {
    let mut state = seed;
    let mut uniform = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        // (0, 1]: never 0, so the logarithm is finite.
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    };
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let (u1, u2) = (uniform(), uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        out.push((std * r * t.cos()) as f32);
        out.push((std * r * t.sin()) as f32);
    }
    out.truncate(n);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_draws_have_the_asked_spread_and_repeat() {
        let a = gaussian(20_000, 0.25, 7);
        assert_eq!(a, gaussian(20_000, 0.25, 7));
        assert_ne!(a, gaussian(20_000, 0.25, 8));
        let mean = a.iter().map(|&x| f64::from(x)).sum::<f64>() / a.len() as f64;
        let var = a
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var.sqrt() - 0.25).abs() < 0.01, "std {}", var.sqrt());
    }

    #[test]
    fn layer_seeds_differ_by_key_and_run_seed() {
        assert_ne!(stream_seed(0, "a.q_proj"), stream_seed(0, "a.k_proj"));
        assert_ne!(stream_seed(0, "a.q_proj"), stream_seed(1, "a.q_proj"));
    }
}
