"""Console entry points (register, simulate, build_dataset): parse arguments, call the library, print results."""
