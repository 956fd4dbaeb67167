site_name: lightning_pdiff
site_description: Distil a Quality-Diversity archive of locomotion policies into a VAE and a latent diffusion model
docs_dir: docs
site_dir: runs/docs_site  # runs/ is ignored by git
strict: true

theme:
  name: material
  font: false  # no web fonts: the site reads offline
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Results: results.md
  - Archives: archives.md
  - Exploring an archive: explorer.md
  - Growing an archive: growing.md
  - Composition and language: composition.md
  - Performance and scale: performance.md
  - Design: design.md
  - Reference:
      - CLI: reference/cli.md
      - API: reference/api.md

hooks:
  - docs/hooks/cli_reference.py

exclude_docs: |
  hooks/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
              warnings: false
