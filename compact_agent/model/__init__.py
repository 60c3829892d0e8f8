"""The network and nothing else: frame tokenizers, unicycle trajectory tokens, the hierarchical memory, the intent
latent and the causal backbone with its losses (docs/model.md)."""
