"""Programs of the seeds' chips on the emulated arithmetic (services/kernels), with float64 twins."""
