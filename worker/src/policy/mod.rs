//! A trained policy as the worker flies it (issue 28, warm starts): the model files
//! (`model.safetensors` + `model.json`, [`card`]), the network as a pure-f64 law ([`law`]),
//! its scalers and input features, and its closed-loop rollout turned into an NLP's first
//! point ([`rollout`]).
//!
//! These live in the worker rather than in `fleet-types` (which depends on the worker) so
//! that a worker, handed a model id, can start its solves from the policy without the
//! trainer's or the coordinator's types; `fleet-types` re-exports them and adds what needs a
//! dataset's columns (fitting the scalers, naming the features, the card's test metrics).

pub mod card;
pub mod features;
pub mod law;
pub mod mlp;
pub mod preprocessing;
pub mod rollout;

pub use card::{
    Architecture, CARD_FILE, FORMAT_VERSION, POLICY_FILES, PolicyCard, SAFETENSORS_FILE,
    file_sha256, load_card, load_layers, safetensors_bytes,
};
pub use features::FeatureMap;
pub use law::NetworkLaw;
pub use preprocessing::Preprocessing;
pub use rollout::{Rollout, WarmStart};
