"""Many captures, files in and files out: a capture against its PSF table (capture_match), the
batch with warm solvers, run log and resume (reconstruct), and the same batch on a dask cluster's
workers (cluster)."""
