site_name: focalsweep
site_description: Computational imaging with multi-focal diffractive optics, on OpenCL
docs_dir: docs
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  *.py
theme:
  name: readthedocs
nav:
  - Overview: index.md
  - Installation: install.md
  - Command line: cli.md
  - Python (notebooks): python.md
  - Devices, precision, FFT: devices.md
  - File formats: files.md
  - Physics and lens designs: physics.md
  - PSF accuracy: accuracy.md
  - Reconstruction: reconstruction.md
  - Capture on a bench: capture.md
  - Lens search and fabrication: optimize.md
  - Benchmarks: benchmarks.md
  - Gallery: gallery.md
  - Source layout: layout.md
  - Status and limits: status.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            extensions:
              - docs/griffe_rst_roles.py:RSTRoles
