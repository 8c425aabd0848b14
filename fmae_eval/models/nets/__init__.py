"""The paper's computation: the Forecast-MAE networks, module by module, as its reference code has them.

``forecast`` (the fine-tuned forecasting model), ``pretrain`` (the masked autoencoder) and
``multiagent`` (the multi-agent baseline), built from ``agent_embedding`` (the neighbourhood-attention
pyramid, ``neighborhood_attention``), ``layers`` (lane embedding, Transformer blocks, heads),
``scene`` (token inputs from a collated batch) and ``masking`` (the pre-training masks). Parameter
names are the paper's, so its checkpoints load. Nothing here knows the fast paths
(``fmae_eval.models.fast``), which rewrite this computation exactly; an import-linter contract
keeps it so.
"""
