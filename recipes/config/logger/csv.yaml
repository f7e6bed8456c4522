# TorchRL CSVLogger: run_dir/scalars/<name>.csv, one "step,value" line per epoch (step = env steps).
backend: csv
