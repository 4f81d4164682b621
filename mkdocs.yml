site_name: torchdnn
site_description: Differential neural networks for identification, observation and control of nonlinear plants, in PyTorch
docs_dir: docs
strict: true

theme:
  name: material
  font: false            # no Google fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_submodules: false
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Concepts: guide/concepts.md
      - torchdnn as a torch library: guide/torch.md
      - Identifiers and learning laws: guide/identification.md
      - Observers: guide/observers.md
      - Controllers: guide/control.md
      - Training: guide/training.md
      - Your own data: guide/own-data.md
      - Sweeps: guide/sweeps.md
      - Command line, run contract, errors: guide/cli.md
  - Tutorials:
      - tutorials/index.md
      - Identify a chaotic system on-line: tutorials/chaotic-identification.md
      - Pre-train, then adapt: tutorials/pretrain-adapt.md
      - Estimate an unmeasured state: tutorials/unmeasured-state.md
      - Your CSV to a model to a controller: tutorials/csv-to-controller.md
      - Your own torch training loop: tutorials/own-training-loop.md
  - Experiments: experiments.md
  - Studies:
      - studies/index.md
      - Chaotic systems (book ch. 7): studies/chaos.md
      - Neuro trajectory tracking (book ch. 6): studies/tracking.md
      - Observers (book 6.2, 8.12): studies/observers.md
      - Robot manipulator (book ch. 8): studies/robot.md
      - Ozonation (book ch. 9): studies/ozonation.md
      - Distillation column (book ch. 10): studies/column.md
      - Inverse optimal control (Ricalde & Sanchez): studies/inverse_optimal.md
      - Backstepping with delays (Ge, Hong & Lee): studies/backstepping.md
      - The main job (pipeline): studies/pipeline.md
  - Theory:
      - theory/index.md
      - Identification and learning laws: theory/identification.md
      - Riccati and Lyapunov equations: theory/riccati.md
      - Control: theory/control.md
      - Observers: theory/observers.md
      - Inverse optimal control: theory/inverse_optimal.md
      - Backstepping with delays: theory/backstepping.md
      - Sweeps: theory/sweep.md
  - Benchmarks: benchmarks.md
  - API reference:
      - reference/index.md
      - torchdnn: reference/torchdnn.md
      - torchdnn.sim: reference/sim.md
      - torchdnn.identifiers: reference/identifiers.md
      - torchdnn.laws: reference/laws.md
      - torchdnn.observers: reference/observers.md
      - torchdnn.control: reference/control.md
      - torchdnn.plants: reference/plants.md
      - torchdnn.linalg: reference/linalg.md
      - torchdnn.data: reference/data.md
      - torchdnn.training: reference/training.md
  - Layout: layout.md
