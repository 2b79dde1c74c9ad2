"""The command-line tools beside training: ONNX export, checkpoint conversion, video to dataset,
pseudo depth. Each module has `build_parser()` and `main(argv)`; the console scripts
(`borejax-export`, ...) and the scripts in the repository's `tools/` run them through `borejax.cli`."""
