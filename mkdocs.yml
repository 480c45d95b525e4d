site_name: abnet
site_description: Attention BarrierNet in PyTorch, neural controllers with provable safety
docs_dir: docs
site_dir: build/site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - The layers: layers.md
  - Safety contract: safety.md
  - A safety filter for any policy: safety_filter.md
  - Your own task: your_own_task.md
  - Reproducing: reproducing.md
  - Pretrained policies: pretrained.md
  - Deploying: deploying.md
  - Results: results.md
  - Notes:
      - notes/index.md
      - notes/2026-12-15-one-sensor-or-one-per-head.md
      - notes/2026-12-16-driving-lower-penalty-outside-c1.md
      - notes/2026-12-16-driving-max-pooling-understeer.md
      - notes/2026-12-16-driving-nothing-learned-from-images.md
      - notes/2026-12-16-driving-open-problems.md
      - notes/2026-12-16-driving-penalties-froze-image-features.md
      - notes/2026-12-16-driving-qp-feasibility-crashes.md
      - notes/2026-12-16-driving-stopped-before-parked-cars.md
      - notes/2026-12-16-driving-teacher-forcing.md
      - notes/2026-12-16-driving-training-steps-not-frames.md
      - notes/2026-12-16-robot-models-safe-but-not-competent.md
      - notes/2026-12-22-bad-input-audit.md
      - notes/2026-12-22-demo-stress.md
      - notes/2026-12-22-one-sensor-uncertainty-split.md
      - notes/2026-12-22-one-sensor-methods.md
      - notes/2026-12-22-one-noise-process-per-table.md
      - notes/2026-12-22-speed-floors.md
      - notes/2026-12-25-safety-filter-gaps.md
  - Design: DESIGN.md
  - API reference:
      - abnet: api/abnet.md
      - abnet.qp: api/qp.md
      - abnet.cbf: api/cbf.md
      - abnet.nn: api/nn.md
      - abnet.envs: api/envs.md
      - abnet.experts: api/experts.md
      - abnet.data: api/data.md
      - abnet.tasks: api/tasks.md
      - abnet.models: api/models.md
      - abnet.checkpoint: api/checkpoint.md
      - abnet.train: api/train.md
      - abnet.eval: api/eval.md
      - abnet.export: api/export.md
      - abnet.reproduce: api/reproduce.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # `from ._x import name as name` marks the public names (STYLE.md)
            extensions:
              - griffe_public_redundant_aliases
            docstring_style: google
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: false
            show_signature_annotations: true
            filters: public
