# TorchRL TensorboardLogger into run_dir (needs: pip install tensorboard).
backend: tensorboard
