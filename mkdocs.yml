# The documentation site: `mkdocs serve` (live), `mkdocs build --strict` (the tests do).
site_name: swarm-shapes
site_description: A distributed, asynchronous swarm emulator for ensemble shape control (Michael & Kumar, RSS 2008)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            heading_level: 2
            docstring_style: google
            # the math's arguments are numpy arrays whose shapes the docstrings give;
            # a parameter the signature does not have still fails the build
            docstring_options:
              warn_missing_types: false
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - The paper's trials: tutorials/paper-trials.md
      - Faults: tutorials/faults.md
      - Robots that estimate their shape: tutorials/consensus.md
      - Trajectories: tutorials/trajectories.md
      - Two machines: tutorials/two-machines.md
  - Reference:
      - Commands: cli.md
      - Every command's options: reference/cli-options.md
      - Scenario files: scenarios.md
      - Every scenario key: reference/scenario-keys.md
      - The run summary: summary.md
      - The wire contract: wire.md
      - Recording, replay and analysis: recording.md
      - Foxglove and Lichtblick: viewer.md
      - API: reference/api.md
  - Design:
      - Architecture: architecture.md
      - The math: math.md
      - Consensus: consensus.md
      - Security and one clock: security.md
  - Benchmarks: benchmarks.md
  - Known limitations: limitations.md
