//! The predictor on the generated modules: the AR top-k decode ([`ArPredictor`]) and the
//! rectified-flow sampler ([`FlowPredictor`]), both behind [`IntentModel`].
//!
//! Both run the shared encoder on the [`History`], then their head:
//!
//! - **AR**: `ar_head` gives the top-10 intent modes (`mode_prob` descending) with one-pass
//!   speed/curvature bin decodes (the speed bin by argmax, the curvature bin by the graph's
//!   `blind.curvature_decode` rule, `models/README.md`). The first `k` modes become the
//!   candidates, their mode probabilities the weights; bins map to their values in
//!   `ar_head::meta` (speed: the bin centres with bin 0 at standstill, curvature: the bin
//!   centres) and [`kinematics::integrate`] turns them into waypoints.
//! - **Flow**: candidate 0 starts from a zero base, candidates 1..9 from N(0,1) bases drawn
//!   from a PCG64 stream seeded with [`history_seed`] of the predictor's seed and the
//!   (sanitised) history: the output depends only on the history and the seed, and every
//!   history gets bases of its own (one fixed set of nine bases for every history made the
//!   quality of a predictor a draw of its seed, see [`history_seed`]), then 10 Euler steps of
//!   the `flow_head` velocity field at `flow_head::EULER_TIMES` (t_i = 1 − (1 − i/10)², the
//!   model's `blind.euler_schedule`), scaled by `flow_head::meta::TRAJ_SCALE` to metres. Weights are
//!   uniform, 1/k. [`FlowPredictor::set_base_scale`] draws the bases from N(0, s²) instead
//!   (wider candidates; an operating point for downstream users, see `docs/aeb.md`).
//!
//! For both, the candidates for `k` are the first `k` of those for [`MAX_K`]: the evaluation
//! may predict once and score every k on prefixes.
//!
//! Both are generic over the [`Build`] of the models they run: [`F32`] (the default,
//! `ArPredictor::new()`, `FlowPredictor::new(seed)`) or [`Int8`], the post-training
//! quantisation (`ArPredictor::<Int8>::default()`, `FlowPredictor::<Int8>::with_seed(seed)`;
//! [`Precision`] picks one at run time).
//!
//! # Input validation
//!
//! Predictors never trust a history: [`sanitize`] runs first, and its result is what the
//! encoder sees. It fixes, in this order:
//!
//! 1. a non-finite speed or curvature (NaN, ±inf): replaced by the latest finite earlier
//!    sample of the same signal, or the earliest finite later one when no earlier exists, or
//!    0 when the signal has no finite sample at all;
//! 2. a negative speed: 0 (the model knows forward driving only);
//! 3. a speed above [`MAX_SPEED_MPS`] (70 m/s): clamped to it;
//! 4. a curvature beyond ±[`MAX_CURVATURE`] (0.25 1/m, the curvature bins' range): clamped.
//!
//! [`InputIssues`] counts each kind of fix so callers can log or reject such histories.
//! Indicator and vehicle-type codes are checked where they are converted:
//! [`History::from_codes`] returns an [`InputError`] naming the step and code.

use rand_distr::{Distribution as _, StandardNormal};
use rand_pcg::Pcg64;
use rand_pcg::rand_core::SeedableRng;

use crate::kinematics;
use crate::models::{ar_head, ar_head_int8, encoder, encoder_int8, flow_head, flow_head_int8};
use crate::types::{
    Distribution, HISTORY_LEN, History, Indicator, IntentModel, MAX_K, STEPS, Trajectory,
    VehicleType,
};

// The heads' shapes must fit the interface types; a checkpoint that changes them fails here.
const _: () = assert!(ar_head::meta::STEPS == STEPS && ar_head::meta::K <= MAX_K);
const _: () = assert!(flow_head::X_T_SHAPE[1] == STEPS && flow_head::X_T_SHAPE[0] <= MAX_K);

/// Speeds above this (m/s, 252 km/h) are clamped by [`sanitize`].
pub const MAX_SPEED_MPS: f32 = 70.0;
/// Curvatures beyond ± this (1/m) are clamped by [`sanitize`]: the range of the AR head's bins.
pub const MAX_CURVATURE: f32 = 0.25;

/// What [`sanitize`] changed: per kind of fix, how many of the 12 samples it touched.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InputIssues {
    /// Non-finite speeds replaced.
    pub non_finite_speed: u8,
    /// Non-finite curvatures replaced.
    pub non_finite_curvature: u8,
    /// Negative speeds set to 0.
    pub negative_speed: u8,
    /// Speeds above [`MAX_SPEED_MPS`] clamped.
    pub excessive_speed: u8,
    /// Curvatures beyond ±[`MAX_CURVATURE`] clamped.
    pub curvature_clamped: u8,
}

impl InputIssues {
    /// True when the history needed no fix.
    pub fn is_clean(&self) -> bool {
        *self == Self::default()
    }
}

/// A history the predictor cannot be given: a code outside its enum's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum InputError {
    /// `indicator[step]` is not 0 (off), 1 (left) or 2 (right).
    #[error("indicator[{step}] = {code}: expected 0 (off), 1 (left) or 2 (right)")]
    Indicator { step: usize, code: i64 },
    /// `vehicle_type` is not 0..=3.
    #[error("vehicle_type = {code}: expected 0 (car), 1 (van), 2 (truck) or 3 (bus)")]
    VehicleType { code: i64 },
}

impl History {
    /// A history from the encoder's raw input codes. Speeds and curvatures are taken as they
    /// are (the predictors [`sanitize`] them); codes outside their range are an error.
    pub fn from_codes(
        speed: [f32; HISTORY_LEN],
        curvature: [f32; HISTORY_LEN],
        indicator: [i64; HISTORY_LEN],
        vehicle_type: i64,
    ) -> Result<Self, InputError> {
        let mut ind = [Indicator::Off; HISTORY_LEN];
        for (step, (slot, &code)) in ind.iter_mut().zip(indicator.iter()).enumerate() {
            *slot = Indicator::from_code(code).ok_or(InputError::Indicator { step, code })?;
        }
        let vehicle_type = VehicleType::from_code(vehicle_type)
            .ok_or(InputError::VehicleType { code: vehicle_type })?;
        Ok(Self {
            speed,
            curvature,
            indicator: ind,
            vehicle_type,
        })
    }
}

/// Replaces each non-finite value by the latest finite earlier one, else the earliest finite
/// later one, else 0. Returns how many it replaced.
fn fill_non_finite(x: &mut [f32; HISTORY_LEN]) -> u8 {
    let mut count = 0;
    let first_finite = x.iter().copied().find(|v| v.is_finite()).unwrap_or(0.0);
    let mut last = first_finite;
    for v in x.iter_mut() {
        if v.is_finite() {
            last = *v;
        } else {
            *v = last;
            count += 1;
        }
    }
    count
}

/// The history the predictors actually encode, and what had to be fixed (see the module
/// docs for the rules). A clean history comes back unchanged, bit for bit.
pub fn sanitize(h: &History) -> (History, InputIssues) {
    let mut out = *h;
    let mut issues = InputIssues {
        non_finite_speed: fill_non_finite(&mut out.speed),
        non_finite_curvature: fill_non_finite(&mut out.curvature),
        ..InputIssues::default()
    };
    for v in out.speed.iter_mut() {
        if *v < 0.0 {
            *v = 0.0;
            issues.negative_speed += 1;
        } else if *v > MAX_SPEED_MPS {
            *v = MAX_SPEED_MPS;
            issues.excessive_speed += 1;
        }
    }
    for c in out.curvature.iter_mut() {
        if c.abs() > MAX_CURVATURE {
            *c = c.clamp(-MAX_CURVATURE, MAX_CURVATURE);
            issues.curvature_clamped += 1;
        }
    }
    (out, issues)
}

/// The raw AR head outputs of one prediction, whichever build made them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArModes {
    /// Top-10 mode probabilities, descending.
    pub mode_prob: [f32; ar_head::meta::K],
    /// Speed bin per mode and step, `[K, STEPS]` row-major.
    pub speed_bin: [i64; ar_head::meta::K * STEPS],
    /// Curvature bin per mode and step, `[K, STEPS]` row-major.
    pub curvature_bin: [i64; ar_head::meta::K * STEPS],
}

impl Default for ArModes {
    fn default() -> Self {
        Self {
            mode_prob: [0.0; ar_head::meta::K],
            speed_bin: [0; ar_head::meta::K * STEPS],
            curvature_bin: [0; ar_head::meta::K * STEPS],
        }
    }
}

/// One build of the three generated graphs: [`F32`] (the models as trained) or [`Int8`]
/// (their post-training quantisation, `<graph>_int8`). The predictors are generic over it;
/// everything around the graphs (sanitising, bases, integration) is shared.
pub trait Build: 'static {
    /// `"f32"` or `"int8"`.
    const NAME: &'static str;
    /// The encoder's arena and IO.
    type Encoder;
    /// The AR head's arena and IO.
    type ArHead;
    /// The flow head's arena.
    type FlowHead;
    fn encoder() -> Self::Encoder;
    fn ar_head() -> Self::ArHead;
    fn flow_head() -> Self::FlowHead;
    /// Encodes a (sanitised) history into `tokens`.
    fn encode(e: &mut Self::Encoder, h: &History, tokens: &mut Tokens);
    /// The AR head's top-10 decode of `tokens`.
    fn decode(a: &mut Self::ArHead, tokens: &Tokens, out: &mut ArModes);
    /// The generated flow sampler (`flow_head::sample`): the `EULER_STEPS` Euler steps of
    /// `EULER_TIMES` and `EULER_DT` from `bases`, the token-only part of the head run once;
    /// `out` in `traj_scale` units.
    fn sample(f: &mut Self::FlowHead, tokens: &Tokens, bases: &FlowState, out: &mut FlowState);
}

/// The f32 modules.
pub enum F32 {}
/// The int8 modules.
pub enum Int8 {}

/// Implements [`Build`] for `$build` on the generated modules `$enc`, `$ar`, `$flow`.
macro_rules! build {
    ($build:ty, $name:literal, $enc:ident, $ar:ident, $flow:ident) => {
        impl Build for $build {
            const NAME: &'static str = $name;
            type Encoder = (Box<$enc::Arena>, Box<$enc::Inputs>, Box<$enc::Outputs>);
            type ArHead = (Box<$ar::Arena>, Box<$ar::Inputs>, Box<$ar::Outputs>);
            type FlowHead = Box<$flow::Arena>;

            fn encoder() -> Self::Encoder {
                (
                    Box::new($enc::Arena::new()),
                    Box::new($enc::Inputs::zeroed()),
                    Box::new($enc::Outputs::zeroed()),
                )
            }

            fn ar_head() -> Self::ArHead {
                (
                    Box::new($ar::Arena::new()),
                    Box::new($ar::Inputs::zeroed()),
                    Box::new($ar::Outputs::zeroed()),
                )
            }

            fn flow_head() -> Self::FlowHead {
                Box::new($flow::Arena::new())
            }

            fn encode(e: &mut Self::Encoder, h: &History, tokens: &mut Tokens) {
                let (arena, inputs, outputs) = e;
                inputs.speed = h.speed;
                inputs.curvature = h.curvature;
                inputs.indicator = h.indicator.map(Indicator::code);
                inputs.vehicle_type = [h.vehicle_type.code()];
                $enc::run(arena, inputs, outputs);
                *tokens = outputs.tokens;
            }

            fn decode(a: &mut Self::ArHead, tokens: &Tokens, out: &mut ArModes) {
                let (arena, inputs, outputs) = a;
                inputs.tokens = *tokens;
                $ar::run(arena, inputs, outputs);
                out.mode_prob = outputs.mode_prob;
                out.speed_bin = outputs.speed_bin;
                out.curvature_bin = outputs.curvature_bin;
            }

            fn sample(
                f: &mut Self::FlowHead,
                tokens: &Tokens,
                bases: &FlowState,
                out: &mut FlowState,
            ) {
                $flow::sample(f, tokens, bases, out);
            }
        }
    };
}

build!(F32, "f32", encoder, ar_head, flow_head);
build!(Int8, "int8", encoder_int8, ar_head_int8, flow_head_int8);

/// The speed (m/s) of a speed-bin index: its value in `ar_head::meta::SPEED_BIN_VALUES` (the
/// bin's centre, but 0 for bin 0, which is mostly standstill: see `models/README.md`). An
/// index outside the table (which a well-formed head never emits) takes the nearest end.
pub fn speed_of_bin(bin: i64) -> f32 {
    let c = &ar_head::meta::SPEED_BIN_VALUES;
    c[bin.clamp(0, c.len() as i64 - 1) as usize]
}

/// The curvature (1/m) of a curvature-bin index: its centre in `ar_head::meta`, nearest end
/// for an index outside the table.
pub fn curvature_of_bin(bin: i64) -> f32 {
    let c = &ar_head::meta::CURVATURE_BIN_CENTERS;
    c[bin.clamp(0, c.len() as i64 - 1) as usize]
}

/// Mode `m` of an AR decode: per-step speeds and curvatures from its bins.
pub fn ar_mode_values(out: &ArModes, m: usize) -> ([f32; STEPS], [f32; STEPS]) {
    let (mut speed, mut curvature) = ([0.0; STEPS], [0.0; STEPS]);
    for j in 0..STEPS {
        speed[j] = speed_of_bin(out.speed_bin[m * STEPS + j]);
        curvature[j] = curvature_of_bin(out.curvature_bin[m * STEPS + j]);
    }
    (speed, curvature)
}

/// The autoregressive head: top-k intent modes with their probabilities as weights.
/// `ArPredictor` runs the f32 modules, `ArPredictor<Int8>` the int8 ones.
pub struct ArPredictor<B: Build = F32> {
    encoder: B::Encoder,
    head: B::ArHead,
    tokens: Box<Tokens>,
    modes: ArModes,
}

impl<B: Build> Default for ArPredictor<B> {
    fn default() -> Self {
        Self {
            encoder: B::encoder(),
            head: B::ar_head(),
            tokens: Box::new([0.0; TOKENS_LEN]),
            modes: ArModes::default(),
        }
    }
}

impl ArPredictor {
    /// The f32 build (`ArPredictor::<Int8>::default()` for the int8 one).
    pub fn new() -> Self {
        Self::default()
    }
}

impl<B: Build> ArPredictor<B> {
    /// The raw head outputs of the last [`IntentModel::predict`] (all 10 modes).
    pub fn outputs(&self) -> &ArModes {
        &self.modes
    }
}

impl<B: Build> IntentModel for ArPredictor<B> {
    fn name(&self) -> &'static str {
        "ar"
    }

    fn predict(&mut self, history: &History, k: usize, out: &mut Distribution) {
        let (h, _) = sanitize(history);
        B::encode(&mut self.encoder, &h, &mut self.tokens);
        B::decode(&mut self.head, &self.tokens, &mut self.modes);
        let k = k.min(MAX_K).min(ar_head::meta::K);
        out.len = k;
        for m in 0..k {
            let (speed, curvature) = ar_mode_values(&self.modes, m);
            kinematics::integrate(&speed, &curvature, &mut out.trajectories[m]);
            out.weights[m] = self.modes.mode_prob[m];
        }
    }
}

const TOKENS_LEN: usize =
    flow_head::TOKENS_SHAPE[0] * flow_head::TOKENS_SHAPE[1] * flow_head::TOKENS_SHAPE[2];

/// The encoder's output as the heads read it.
pub type Tokens = [f32; TOKENS_LEN];

/// Flow state: K candidates × 10 waypoints × (x, y), in `traj_scale` units.
pub type FlowState = [f32; flow_head::X_T_SHAPE[0] * flow_head::X_T_SHAPE[1] * 2];

/// The rectified-flow head: candidate 0 deterministic, 1..9 from seeded Gaussian bases;
/// uniform weights. `FlowPredictor` runs the f32 modules, `FlowPredictor<Int8>` the int8 ones.
pub struct FlowPredictor<B: Build = F32> {
    seed: u64,
    base_scale: f32,
    encoder: B::Encoder,
    head: B::FlowHead,
    tokens: Box<Tokens>,
    bases: Box<FlowState>,
    state: Box<FlowState>,
}

impl FlowPredictor {
    /// The f32 sampler whose Gaussian bases come from `seed`: the same history and seed give
    /// bit-identical candidates.
    pub fn new(seed: u64) -> Self {
        Self::with_seed(seed)
    }

    /// Fills `x` with the bases: zeros for candidate 0, N(0,1) for the others, drawn in
    /// row-major order from a PCG64 stream seeded with `seed`. A prediction draws them from
    /// [`history_seed`]`(predictor seed, sanitised history)`.
    pub fn bases(seed: u64, x: &mut FlowState) {
        Self::bases_scaled(seed, 1.0, x);
    }

    /// [`FlowPredictor::bases`] with every Gaussian value multiplied by `scale` (N(0, scale²)
    /// bases; `1` gives the same bits as `bases`).
    pub fn bases_scaled(seed: u64, scale: f32, x: &mut FlowState) {
        let per_candidate = flow_head::X_T_SHAPE[1] * 2;
        let mut rng = Pcg64::seed_from_u64(seed);
        x[..per_candidate].fill(0.0);
        for v in x[per_candidate..].iter_mut() {
            let z: f32 = StandardNormal.sample(&mut rng);
            *v = scale * z;
        }
    }
}

impl<B: Build> FlowPredictor<B> {
    /// This build's sampler with Gaussian bases from `seed`.
    pub fn with_seed(seed: u64) -> Self {
        Self {
            seed,
            base_scale: 1.0,
            encoder: B::encoder(),
            head: B::flow_head(),
            tokens: Box::new([0.0; TOKENS_LEN]),
            bases: Box::new([0.0; flow_head::X_T_SHAPE[0] * flow_head::X_T_SHAPE[1] * 2]),
            state: Box::new([0.0; flow_head::X_T_SHAPE[0] * flow_head::X_T_SHAPE[1] * 2]),
        }
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn set_seed(&mut self, seed: u64) {
        self.seed = seed;
    }

    /// The standard deviation of the Gaussian bases (1 unless set).
    pub fn base_scale(&self) -> f32 {
        self.base_scale
    }

    /// Draws the bases of candidates 1..K-1 from N(0, scale²) instead of the N(0, 1) the head
    /// was trained from: above 1 the candidates spread wider (candidate 0, from the zero base,
    /// does not change). An operating-point control for downstream users such as the AEB
    /// trigger, not part of the model. `false`, with the scale unchanged, unless `scale` is
    /// finite and in (0, 4].
    pub fn set_base_scale(&mut self, scale: f32) -> bool {
        let ok = base_scale_ok(scale);
        if ok {
            self.base_scale = scale;
        }
        ok
    }
}

/// The seed of one prediction's Gaussian bases: 64-bit FNV-1a over `seed` (8 bytes, little
/// endian), then the history as the encoder sees it: the bits of each speed, then of each
/// curvature (4 bytes each, little endian), the indicator codes and the vehicle-type code (one
/// byte each). Identical histories and seeds give identical bases; different histories give
/// independent ones (up to hash collisions).
///
/// Why not one set of bases for every history: nine Gaussian bases in 20 dimensions are a
/// small sample, and with the same nine for every history the open-loop and AEB results were
/// those of that one draw. On the NGSIM validation windows the flow head's minFDE@10 with one
/// fixed set ranged over 0.45–0.68 m between seeds 0–7 (MR@10 3.8–8.8 %), and with bases per
/// history over 0.51–0.52 m (4.7–4.9 %) between seeds 0–3 (`models/training/README.md`).
pub fn history_seed(seed: u64, h: &History) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let eat = |acc: u64, bytes: &[u8]| {
        bytes
            .iter()
            .fold(acc, |a, &b| (a ^ u64::from(b)).wrapping_mul(PRIME))
    };
    let mut acc = eat(OFFSET, &seed.to_le_bytes());
    for v in h.speed.iter().chain(&h.curvature) {
        acc = eat(acc, &v.to_bits().to_le_bytes());
    }
    for i in &h.indicator {
        acc = eat(acc, &[i.code() as u8]);
    }
    eat(acc, &[h.vehicle_type.code() as u8])
}

/// The largest base scale [`FlowPredictor::set_base_scale`] takes.
pub const MAX_BASE_SCALE: f32 = 4.0;

/// Whether [`FlowPredictor::set_base_scale`] takes `scale`: finite and in (0, [`MAX_BASE_SCALE`]].
pub fn base_scale_ok(scale: f32) -> bool {
    scale.is_finite() && scale > 0.0 && scale <= MAX_BASE_SCALE
}

impl<B: Build> IntentModel for FlowPredictor<B> {
    fn name(&self) -> &'static str {
        "flow"
    }

    fn predict(&mut self, history: &History, k: usize, out: &mut Distribution) {
        let (h, _) = sanitize(history);
        B::encode(&mut self.encoder, &h, &mut self.tokens);
        FlowPredictor::bases_scaled(
            history_seed(self.seed, &h),
            self.base_scale,
            &mut self.bases,
        );
        B::sample(&mut self.head, &self.tokens, &self.bases, &mut self.state);
        let k = k.min(MAX_K).min(flow_head::meta::K);
        let scale = flow_head::meta::TRAJ_SCALE;
        out.len = k;
        for c in 0..k {
            let traj: &mut Trajectory = &mut out.trajectories[c];
            for (j, p) in traj.iter_mut().enumerate() {
                let i = (c * STEPS + j) * 2;
                *p = [self.state[i] * scale[0], self.state[i + 1] * scale[1]];
            }
            out.weights[c] = 1.0 / k as f32;
        }
    }
}

/// Which build of the models a predictor runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Precision {
    F32,
    Int8,
}

impl Precision {
    pub const ALL: [Self; 2] = [Self::F32, Self::Int8];

    /// `"f32"` or `"int8"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => F32::NAME,
            Self::Int8 => Int8::NAME,
        }
    }

    /// The precision of a name as [`Precision::name`] writes it.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// A fresh AR predictor of this build.
    pub fn ar(self) -> Box<dyn IntentModel> {
        match self {
            Self::F32 => Box::new(ArPredictor::<F32>::default()),
            Self::Int8 => Box::new(ArPredictor::<Int8>::default()),
        }
    }

    /// A fresh flow predictor of this build, bases from `seed`.
    pub fn flow(self, seed: u64) -> Box<dyn IntentModel> {
        match self {
            Self::F32 => Box::new(FlowPredictor::<F32>::with_seed(seed)),
            Self::Int8 => Box::new(FlowPredictor::<Int8>::with_seed(seed)),
        }
    }

    /// [`Precision::flow`] with N(0, `base_scale`²) bases
    /// ([`FlowPredictor::set_base_scale`]); `None` when the scale is not finite and in (0, 4].
    pub fn flow_scaled(self, seed: u64, base_scale: f32) -> Option<Box<dyn IntentModel>> {
        fn make<B: Build + 'static>(seed: u64, s: f32) -> Option<Box<dyn IntentModel>> {
            let mut f = FlowPredictor::<B>::with_seed(seed);
            f.set_base_scale(s)
                .then(|| Box::new(f) as Box<dyn IntentModel>)
        }
        match self {
            Self::F32 => make::<F32>(seed, base_scale),
            Self::Int8 => make::<Int8>(seed, base_scale),
        }
    }
}
