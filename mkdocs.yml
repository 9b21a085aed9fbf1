site_name: formation_jax
site_description: A differentiable JAX simulator and gain tuner for distributed formation control of networked mechanical systems
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  _hooks/


theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

hooks:
  - docs/_hooks/pages.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - How it computes: computation.md
  - Guides:
      - Command line: guides/cli.md
      - Sizing, progress and Ctrl-C: guides/resources.md
      - Communication, actuators, sensors: guides/communication.md
      - Tuning the gains: guides/tuning.md
      - Monte Carlo: guides/monte-carlo.md
      - Several devices and hosts: guides/multi-host.md
      - The PDE view: guides/pde.md
  - Notebooks:
      - The paper's example: notebooks/01_paper_example.md
      - Scalability and real communication: notebooks/02_scalability.md
      - Tuning: notebooks/03_tuning.md
      - Monte Carlo: notebooks/04_monte_carlo.md
  - API reference:
      - Simulation: api/simulation.md
      - Graphs, agents, references: api/building-blocks.md
      - Control and checks: api/control.md
      - Settings beyond the paper: api/settings.md
      - Solvers: api/solvers.md
      - PDE view, scalability, plots: api/analysis.md
      - Devices, processes and resources: api/devices.md
      - tuning: api/tuning.md
  - Benchmarks: benchmarks.md
