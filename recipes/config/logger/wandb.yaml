# TorchRL WandbLogger into run_dir (needs: pip install wandb). Offline unless logger.offline=false.
backend: wandb
offline: true
project: torchrl-ebp
