"""Flax NNX models: the base policy (`policy`) and the verifier's parts (`vit`, `decoder`, `lora`,
`verifier`). Import the submodule you need; nothing is re-exported here, so importing one model
does not build or import the others."""
