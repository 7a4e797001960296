//! Training manifests: one TOML file per experiment. Unknown keys are errors (a typo must not silently fall
//! back to a default), and every section has the paper's defaults where the paper gives them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub data: DataConfig,
    #[serde(default)]
    pub model: ModelConfig,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    #[serde(default)]
    pub ablation: AblationConfig,
    #[serde(default)]
    pub output: OutputConfig,
    #[serde(default)]
    pub eval: EvalConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Output directories of `prep run` (each holds shards.json); relative to the manifest's directory.
    pub shards: Vec<PathBuf>,
    /// n: the sample pairs O_t with O_{t+n} (LWVQ's window). Default: the action chunk K, as in the paper
    /// ("a fixed temporal window n, corresponding to the action-chunk length"); another value is allowed
    /// and warned about.
    #[serde(default)]
    pub gap: Option<usize>,
    /// K: the action chunk length the policy predicts (8 for LIBERO).
    #[serde(default = "default_chunk")]
    pub chunk: usize,
    /// Episodes held out for evaluation, spread over the tasks (seeded by `train.seed`; the split is
    /// written to `<log_dir>/split.json`).
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: usize,
    /// Episodes per shuffle window: the loader holds at most three windows of frames (u8, at
    /// `image_size`), whatever the dataset's size. Larger mixes more episodes into each batch.
    #[serde(default = "default_shuffle_episodes")]
    pub shuffle_episodes: usize,
    /// Image side the loader resizes frames to.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
}

/// DINOv2's patch size (a geometry backbone sees `image_size / 14` patches per side).
pub const DINOV2_PATCH: usize = 14;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub patch: usize,
    pub region_tokens: usize,
    pub world_tokens: usize,
    pub codebook_size: usize,
    pub codebook_dim: usize,
    pub variation_tokens: usize,
    pub policy_depth: usize,
    /// Which region tokens are T_r' (the world knowledge's region part, supervised by the motion decoder):
    /// both encoders have region tokens; `mean` (default) averages the two sets, so both are kept and
    /// supervised at the paper's count of 64; `geometry` keeps only the geometry encoder's (the semantic
    /// encoder's are then computed and unused).
    pub region_tokens_from: RegionTokens,
    /// Give the policy the proprioceptive state (`observation.state` at t) as one more token
    /// (OpenVLA-OFT's LIBERO recipe uses it; the paper does not say).
    pub proprioception: bool,
    /// Give the policy the wrist camera's frame at t as patch tokens (`observation.images.wrist`;
    /// OpenVLA-OFT's LIBERO recipe uses it; the paper does not say).
    pub wrist_camera: bool,
    /// Transformer layers of LWVQ's sequence encoder and of its decoder (each).
    pub lwvq_layers: usize,
    /// Transformer layers of each PWKE label decoder (Eq. 4's f_Dec; "lightweight").
    pub decoder_layers: usize,
    /// A Depth-Anything V2 checkpoint (file, or a weights directory as `prep run --weights` takes) whose
    /// DINOv2 encoder, frozen, gives the geometry encoder its patch tokens instead of a linear patch
    /// embedding. `data.image_size` must then be a multiple of 14.
    pub geometry_backbone: Option<PathBuf>,
    /// What PWKE's two encoders are: `scratch` (default: ViTs of `dim`/`depth`/`heads` trained from
    /// nothing) or `openvla`: OpenVLA's pretrained SigLIP (semantic encoder) and DINOv2 (geometry encoder)
    /// from `model.weights`, each with PWKE's region and world tokens inside it, LoRA on its linear layers
    /// and its outputs projected to `dim`. `data.image_size` must then be the checkpoint's image size.
    pub backbone: BackboneKind,
    /// The OpenVLA weights directory for `backbone = "openvla"`: `openvla/openvla-7b` as Hugging Face
    /// publishes it (config.json + sharded safetensors), or a reduced test model (deltavla-openvla.json).
    pub weights: Option<PathBuf>,
    /// LoRA rank and α of the pretrained encoders' adapters (the paper: r = 32, α = 64).
    pub lora_rank: usize,
    pub lora_alpha: f64,
    /// The dtype the frozen pretrained weights of `model.weights` are stored in: `f16` halves them
    /// (products with them run in f16, adapters and everything trainable stay f32), `f32`, or `auto`
    /// (f16 on a wgpu device that has it, `SHADER_F16`; f32 on the CPU).
    pub weights_dtype: WeightsDtype,
    /// Run attention and the VQ nearest-code search as the fused ops (WGSL kernels on wgpu, the same ops in
    /// plain Burn on the CPU). `false`: the plain Burn formulation (dense attention bias, distance matrix +
    /// argmin), kept as the baseline the fused path is tested and benchmarked against.
    pub fused_kernels: bool,
    /// The instruction tokenizer: a Hugging Face `tokenizer.json` (or a directory holding one, as a
    /// pretrained model ships it). Unset: the shipped LIBERO WordPiece tokenizer.
    pub tokenizer: Option<PathBuf>,
    /// Tokens per instruction, padding included. A longer instruction is an error naming its episode,
    /// never cut (LIBERO's longest has 19 tokens with the shipped tokenizer).
    pub instruction_tokens: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        // The paper's token counts and codebook; small widths so the default trains on a CPU.
        ModelConfig {
            dim: 64,
            depth: 2,
            heads: 4,
            patch: 16,
            region_tokens: 64,
            world_tokens: 9,
            codebook_size: 8,
            codebook_dim: 32,
            variation_tokens: 4,
            policy_depth: 2,
            region_tokens_from: RegionTokens::Mean,
            proprioception: false,
            wrist_camera: false,
            lwvq_layers: 1,
            decoder_layers: 1,
            geometry_backbone: None,
            backbone: BackboneKind::Scratch,
            weights: None,
            lora_rank: 32,
            lora_alpha: 64.0,
            weights_dtype: WeightsDtype::Auto,
            fused_kernels: true,
            tokenizer: None,
            instruction_tokens: 32,
        }
    }
}

/// `model.backbone`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    Scratch,
    Openvla,
}

/// `model.weights_dtype`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightsDtype {
    Auto,
    F32,
    F16,
}

/// `model.region_tokens_from`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RegionTokens {
    Mean,
    Geometry,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageName {
    Pwke,
    Lwvq,
    Policy,
    All,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// Burn's pure-Rust CPU backend.
    Cpu,
    Wgpu,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub stage: StageName,
    pub batch_size: usize,
    /// Steps per stage.
    pub pwke_steps: usize,
    pub lwvq_steps: usize,
    pub policy_steps: usize,
    pub seed: u64,
    pub backend: Backend,
    /// λ_var: weight of the variation loss in the policy stage.
    pub lambda_var: f32,
    /// Background threads preparing batches.
    pub loader_threads: usize,
    /// Every this many LWVQ steps, codes no row of the batch chose are replaced by the batch's
    /// worst-quantised encoder outputs (dead-code reset; 0 = never).
    pub codebook_reset_every: usize,
    /// β of the LWVQ loss `reconstruction + codebook + β · commitment`.
    pub commitment_beta: f64,
    /// EMA codebook updates instead of the codebook loss: after each LWVQ step every code moves to the
    /// running mean of the encoder outputs assigned to it (this decay, Laplace smoothing
    /// `codebook_ema_eps`). Unset: the codebook learns through the codebook loss.
    pub codebook_ema_decay: Option<f64>,
    pub codebook_ema_eps: f64,
    /// Weights of L_cur's terms (the PWKE decoders' MSE per label map).
    pub l_cur_weights: CurrentLossWeights,
    /// Burn's gradient checkpointing on the training device: the outputs of memory-bound operations
    /// (element-wise, normalisation, activation) are recomputed in the backward pass instead of kept, for
    /// a lower peak memory at the cost of that recomputation; matrix products and the fused attention
    /// keep their outputs. Same results either way. It pays when every parameter trains (0.56× the
    /// activations, measured); under LoRA it keeps more, not less (1.34×), so leave it off there.
    pub gradient_checkpointing: bool,
    /// Gradient accumulation: each optimiser step sums the gradients of this many micro-batches of
    /// `batch_size / accumulation_steps` samples (their mean loss), so a batch that does not fit in memory
    /// at once still trains as one step. 1 = off. LWVQ's codebook EMA and dead-code reset see the last
    /// micro-batch.
    pub accumulation_steps: usize,
}

/// `[train.l_cur_weights]`: the weight of each PWKE decoder's MSE in L_cur (the paper sums them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CurrentLossWeights {
    pub motion: f64,
    pub depth: f64,
    pub semantics: f64,
}

impl Default for CurrentLossWeights {
    fn default() -> Self {
        CurrentLossWeights {
            motion: 1.0,
            depth: 1.0,
            semantics: 1.0,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            stage: StageName::All,
            batch_size: 64,
            pwke_steps: 60_000,
            lwvq_steps: 30_000,
            policy_steps: 60_000,
            seed: 0,
            backend: Backend::Cpu,
            lambda_var: 1.0,
            loader_threads: 2,
            codebook_reset_every: 10,
            commitment_beta: 0.25,
            codebook_ema_decay: None,
            codebook_ema_eps: 1e-5,
            l_cur_weights: CurrentLossWeights::default(),
            gradient_checkpointing: false,
            accumulation_steps: 1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    Constant,
    Cosine,
    Linear,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerConfig {
    /// AdamW learning rate of the PWKE and policy stages (paper: 5e-4).
    pub lr: f64,
    /// AdamW learning rate of the LWVQ stage (paper: 1e-4).
    pub lwvq_lr: f64,
    pub weight_decay: f32,
    pub warmup_steps: usize,
    pub schedule: Schedule,
    /// Clip the global gradient norm to this (0 = off).
    pub grad_clip: f32,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig {
            lr: 5e-4,
            lwvq_lr: 1e-4,
            weight_decay: 0.01,
            warmup_steps: 500,
            schedule: Schedule::Cosine,
            grad_clip: 1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VariationKind {
    /// ΔVLA: quantised latent variation from the frozen LWVQ encoder.
    Latent,
    /// Continuous (unquantised) variation features.
    Continuous,
    /// Reconstruct the full future world knowledge instead of its variation.
    Future,
}

/// The paper's ablation switches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AblationConfig {
    /// PWKE: region tokens may not attend to world tokens (false = fully bidirectional).
    pub masked_attention: bool,
    /// FiLM conditioning of the region FFN on the instruction.
    pub film: bool,
    pub semantic_cues: bool,
    pub depth_cues: bool,
    /// Separate variation tokens and codebooks per modality (false = shared).
    pub separated_variation: bool,
    pub variation: VariationKind,
    /// Table VIII: the fraction (0..0.5) of prior-label cells corrupted during PWKE training — motion-mask
    /// cells flipped, depth and semantic cells given another cell's values (same sample).
    pub prior_noise: f32,
    /// Table V "w/o CV-Atten": `false` gives the policy full attention (whatever the codebook sharing).
    pub cv_atten: bool,
    /// Table V "w/o LWVQ": `false` drops the variation tokens, L_var and the LWVQ phase.
    pub lwvq: bool,
}

impl Default for AblationConfig {
    fn default() -> Self {
        AblationConfig {
            masked_attention: true,
            film: true,
            semantic_cues: true,
            depth_cues: true,
            separated_variation: true,
            variation: VariationKind::Latent,
            prior_noise: 0.0,
            cv_atten: true,
            lwvq: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    pub checkpoint_dir: PathBuf,
    pub log_dir: PathBuf,
    /// Save a checkpoint every this many steps (and at the end of each stage).
    pub checkpoint_every: usize,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            checkpoint_dir: PathBuf::from("runs/checkpoints"),
            log_dir: PathBuf::from("runs/logs"),
            checkpoint_every: 1000,
        }
    }
}

/// Closed-loop evaluation in the LIBERO simulator during training: every `closed_loop_every` policy steps
/// the model is served on loopback and `script` (eval/libero_eval.py) drives the simulator against it;
/// the checkpoint with the highest success rate is kept as `<checkpoint_dir>/policy/best`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Policy steps between closed-loop evaluations (a multiple of `output.checkpoint_every`, so each one
    /// has a checkpoint to keep). Unset: none during training.
    pub closed_loop_every: Option<usize>,
    /// The Python interpreter with the simulator installed (eval/install.sh's venv); a bare name is looked
    /// up on PATH.
    pub python: PathBuf,
    /// The evaluation client, relative to the manifest's directory.
    pub script: Option<PathBuf>,
    pub suites: Vec<String>,
    /// Task ids within each suite; unset: every task.
    pub tasks: Option<Vec<usize>>,
    /// Trials per task (the paper: 50).
    pub trials: usize,
    /// Simulator steps per trial; unset: the suite's standard budget.
    pub max_steps: Option<usize>,
    /// More arguments for the script, passed as given.
    pub args: Vec<String>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            closed_loop_every: None,
            python: PathBuf::from("python3"),
            script: None,
            suites: vec!["libero_spatial".into()],
            tasks: None,
            trials: 50,
            max_steps: None,
            args: Vec::new(),
        }
    }
}

fn default_chunk() -> usize {
    8
}
fn default_eval_episodes() -> usize {
    1
}
fn default_shuffle_episodes() -> usize {
    8
}
fn default_image_size() -> usize {
    64
}

impl Manifest {
    /// Reads and checks a manifest; relative paths in it are resolved against its directory.
    pub fn load(path: &Path) -> Result<Manifest> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let mut manifest: Manifest = toml::from_str(&text).map_err(|e| TrainError::Manifest {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &PathBuf| {
            if p.is_absolute() {
                p.clone()
            } else {
                base.join(p)
            }
        };
        manifest.data.shards = manifest.data.shards.iter().map(resolve).collect();
        manifest.output.checkpoint_dir = resolve(&manifest.output.checkpoint_dir);
        manifest.output.log_dir = resolve(&manifest.output.log_dir);
        manifest.model.geometry_backbone = manifest.model.geometry_backbone.as_ref().map(resolve);
        manifest.model.tokenizer = manifest.model.tokenizer.as_ref().map(resolve);
        manifest.model.weights = manifest.model.weights.as_ref().map(resolve);
        manifest.eval.script = manifest.eval.script.as_ref().map(resolve);
        if manifest.eval.python.components().count() > 1 {
            manifest.eval.python = resolve(&manifest.eval.python);
        }
        manifest.check(path)?;
        Ok(manifest)
    }

    fn check(&self, path: &Path) -> Result<()> {
        let fail = |reason: String| {
            Err(TrainError::Manifest {
                path: path.to_path_buf(),
                reason,
            })
        };
        if self.data.shards.is_empty() {
            return fail("data.shards lists no shard directories".into());
        }
        if self.data.chunk == 0
            || self.train.batch_size == 0
            || self.data.shuffle_episodes == 0
            || self.model.instruction_tokens == 0
        {
            return fail(
                "data.chunk, data.shuffle_episodes, train.batch_size and model.instruction_tokens must be positive".into(),
            );
        }
        let k = self.train.accumulation_steps;
        if k == 0 || !self.train.batch_size.is_multiple_of(k) {
            return fail(format!(
                "train.accumulation_steps ({k}) must be positive and divide train.batch_size ({})",
                self.train.batch_size
            ));
        }
        if !self.model.dim.is_multiple_of(self.model.heads.max(1)) {
            return fail(format!(
                "model.dim {} is not a multiple of model.heads {}",
                self.model.dim, self.model.heads
            ));
        }
        let head_dim = self.model.dim / self.model.heads.max(1);
        let widest = deltavla_kernels::attention::MAX_DIM;
        if self.model.fused_kernels && (head_dim > widest || self.model.codebook_dim > widest) {
            return fail(format!(
                "model.fused_kernels supports head widths (dim / heads = {head_dim}) and codebook_dim ({}) up to {widest}; set model.fused_kernels = false for wider ones",
                self.model.codebook_dim
            ));
        }
        if !self.data.image_size.is_multiple_of(self.model.patch.max(1)) {
            return fail(format!(
                "data.image_size {} is not a multiple of model.patch {}",
                self.data.image_size, self.model.patch
            ));
        }
        if self.model.geometry_backbone.is_some()
            && !self.data.image_size.is_multiple_of(DINOV2_PATCH)
        {
            return fail(format!(
                "model.geometry_backbone needs data.image_size to be a multiple of {DINOV2_PATCH}, got {}",
                self.data.image_size
            ));
        }
        match (self.model.backbone, &self.model.weights) {
            (BackboneKind::Openvla, None) => {
                return fail("model.backbone = \"openvla\" needs model.weights (an OpenVLA weights directory)".into())
            }
            (BackboneKind::Openvla, Some(_)) if self.model.geometry_backbone.is_some() => {
                return fail("model.geometry_backbone and model.backbone = \"openvla\" exclude each other (OpenVLA brings its own DINOv2)".into())
            }
            (BackboneKind::Scratch, Some(_)) => {
                return fail("model.weights is only read with model.backbone = \"openvla\"".into())
            }
            _ => {}
        }
        if self.model.backbone == BackboneKind::Openvla
            && (self.model.lora_rank == 0 || !self.model.lora_alpha.is_finite())
        {
            return fail("model.lora_rank must be positive and model.lora_alpha a number".into());
        }
        if self.train.commitment_beta < 0.0 || !self.train.commitment_beta.is_finite() {
            return fail(format!(
                "train.commitment_beta must be a non-negative number, got {}",
                self.train.commitment_beta
            ));
        }
        if let Some(decay) = self.train.codebook_ema_decay {
            if !(decay > 0.0 && decay < 1.0) || self.train.codebook_ema_eps <= 0.0 {
                return fail(format!(
                    "train.codebook_ema_decay must be in (0, 1) and train.codebook_ema_eps positive, got {decay} and {}",
                    self.train.codebook_ema_eps
                ));
            }
        }
        if let Some(every) = self.eval.closed_loop_every {
            let checkpoints = self.output.checkpoint_every.max(1);
            if every == 0 || !every.is_multiple_of(checkpoints) {
                return fail(format!(
                    "eval.closed_loop_every ({every}) must be a positive multiple of output.checkpoint_every ({checkpoints}): each evaluated step needs its checkpoint"
                ));
            }
            if self.eval.script.is_none() {
                return fail(
                    "eval.closed_loop_every needs eval.script (the path of eval/libero_eval.py)"
                        .into(),
                );
            }
            if self.eval.trials == 0 || self.eval.suites.is_empty() {
                return fail("eval.trials and eval.suites must not be empty".into());
            }
        }
        if !(0.0..=0.5).contains(&self.ablation.prior_noise) {
            return fail(format!(
                "ablation.prior_noise must be in 0..0.5, got {}",
                self.ablation.prior_noise
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(eval: &str) -> std::result::Result<Manifest, String> {
        let dir =
            std::env::temp_dir().join(format!("deltavla-manifest-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.toml");
        let text =
            format!("[data]\nshards = [\"s\"]\n[output]\ncheckpoint_every = 10\n[eval]\n{eval}");
        std::fs::write(&path, text).unwrap();
        Manifest::load(&path).map_err(|e| e.to_string())
    }

    #[test]
    fn closed_loop_evaluation_needs_a_script_and_a_checkpointed_step() {
        let ok = load("closed_loop_every = 20\nscript = \"eval.py\"\npython = \"venv/bin/python\"")
            .unwrap();
        // Paths are the manifest's: the script and a python path resolve against its directory, a bare
        // interpreter name is left for PATH.
        let base =
            std::env::temp_dir().join(format!("deltavla-manifest-eval-{}", std::process::id()));
        assert_eq!(ok.eval.script, Some(base.join("eval.py")));
        assert_eq!(ok.eval.python, base.join("venv/bin/python"));
        assert_eq!(load("").unwrap().eval.python, PathBuf::from("python3"));
        let off_grid = load("closed_loop_every = 15\nscript = \"eval.py\"").unwrap_err();
        assert!(
            off_grid.contains("multiple of output.checkpoint_every (10)"),
            "{off_grid}"
        );
        let no_script = load("closed_loop_every = 20").unwrap_err();
        assert!(no_script.contains("needs eval.script"), "{no_script}");
        let typo = load("closed_loop_evry = 20").unwrap_err();
        assert!(typo.contains("unknown field"), "{typo}");
    }
}
