site_name: topicfm-jax
site_description: TopicFM and TopicFM+ image matching in JAX/Flax
docs_dir: docs
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - mkdocs_hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Matching: matching.md
  - Official checkpoints and parity: checkpoints.md
  - TopicFM+: topicfm-plus.md
  - Training: training.md
  - Evaluation: evaluation.md
  - SfM and visual localization: sfm.md
  - 'SfM: design notes': sfm-design.md
  - Benchmarks: benchmarks.md
  - How it works: how-it-works.md
  - Errors and limits: errors.md
  - Shipped weights: weights.md
  - Writing examples: writing-examples.md
  - API reference:
      - Overview: api/index.md
      - Matching: api/matching.md
      - Configuration: api/config.md
      - Images, weights and checkpoints: api/io.md
      - Geometry and pictures: api/geometry.md
      - SfM: api/sfm.md
      - Evaluation: api/evaluation.md
      - Training: api/training.md

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            show_symbol_type_heading: true

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
