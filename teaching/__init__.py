"""Teaching: episode kernels, experiment runner, the sans-I/O teaching session."""
