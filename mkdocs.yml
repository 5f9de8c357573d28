site_name: ftdo-jax
site_description: Differentiable, batched JAX simulator and gain tuner for fixed-time control of robot arms
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default

nav:
  - Home: index.md
  - Workflows:
      - Reproducing the paper: reproduce.md
      - Monte Carlo and sweeps: montecarlo.md
      - Gain tuning: tuning.md
      - Performance: performance.md
      - Arms with n links: planar.md
      - Your own arm (URDF, MJCF): spatial.md
      - Sampled-data control: sampled.md
      - Fixed-time bounds: bounds.md
  - Library:
      - Using the library: library.md
      - Your own controller, arm or recorder: extending.md
      - API reference: api.md
      - Equation tests and mutation testing: mutation.md
  - Paper notes: paper-notes.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            show_signature_annotations: false
            separate_signature: true
