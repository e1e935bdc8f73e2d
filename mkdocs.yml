# The user guide as a site: mkdocs build --strict (pip install -e ".[docs]"), CI runs it.
site_name: aero_jax
site_description: The problem-formulation study of Schaefer et al. on the Quanser Aero 2, in JAX
docs_dir: docs
site_dir: site
strict: true
# The griffe extension the API reference loads is code, not a page of the site.
exclude_docs: |
  _griffe/

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: README.md
  - User guide:
      - Getting started: getting-started.md
      - The environment API: environment.md
      - Python API: python-api.md
      - gymnasium: gymnasium.md
      - The study: study.md
      - Several hosts: hosts.md
      - Modelling choices: choices.md
      - Randomization: randomization.md
      - Tuning: tuning.md
      - Use and export a policy: policies.md
      - The device: device.md
      - Identification: identification.md
      - Findings: findings.md
      - Performance: performance.md
      - Development: development.md
  - Beside the code:
      - The plant: plant.md
      - SB3 PPO, line by line: ppo-semantics.md
      - Architecture: architecture.md
      - The device side: hardware.md
      - Exporting a policy: export.md
  - API reference:
      - api/index.md
      - Environment: api/env.md
      - Task: api/task.md
      - Learner: api/learner.md
      - Adapters: api/adapters.md
      - Export: api/export.md
      - Configuration and statistics: api/config.md

# The guide links into the checkout (results/reference/, CHANGELOG.md, the package's files), which
# is not part of the site: those links are reported as info, not failures. tests/test_docs.py
# checks that every relative link of a page resolves in the repository instead.
validation:
  links:
    not_found: info
    anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_griffe/rst_roles.py:RstRoles  # :func:`x` and the like as code spans
            # The docstrings are RST-ish prose (``code``, :mod:/:func: roles, "Args:" rarely):
            # no section parsing, so nothing is misread as a malformed section.
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
