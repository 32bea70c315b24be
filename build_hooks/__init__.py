"""What the package build runs: generate and compile the bundled models' kernels."""
