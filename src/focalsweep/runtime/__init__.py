"""The OpenCL runtime below the physics: the devices there are and the one a process uses
(device_list, device_choice, device), the ICD vendors folder for pip's runtimes (icd), typed kernel
calls (typed_kernels), measured work-group choices (tuning) and the FFT backends with their fast
sizes and measured choice (fft, fft_sizes, fft_choice). It imports no physics."""
