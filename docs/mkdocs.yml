# The docs site: MkDocs Material + mkdocstrings. Build it from the repository's top:
#   mkdocs build --strict -f docs/mkdocs.yml      (the site lands in build/docs-site, git-ignored)
#   mkdocs serve -f docs/mkdocs.yml               (a live preview)
# The pages are docs/*.md themselves (docs_dir: this folder), so the README's links to them work on
# GitHub too. Give -f a path relative to the working directory: MkDocs refuses a config whose folder
# is its docs_dir when the config's path is absolute or the command runs inside docs/.
site_name: blur-env
site_description: Fast-rate state from slow, motion-blurred camera frames; a tip-tilt mirror Gymnasium env
docs_dir: .
site_dir: ../build/docs-site
# this file and the hooks are no pages (docs/results/ is copied as it is: the figures, tables
# and run files)
exclude_docs: |
  /mkdocs.yml
  /hooks/
# the docstrings' Sphinx roles (:class:`~pkg.Name`) as links into the API reference
hooks:
  - hooks/sphinx_roles.py
strict: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

nav:
  - Home: index.md
  - Install: install.md
  - Guide:
      - The task: task.md
      - Choosing an estimator: estimators.md
      - Control and RL: control.md
      - Batched envs: vector.md
      - The command line: cli.md
      - Hardware configs: config.md
      - Recordings: recording.md
      - Saving and loading: persist.md
      - Measured PSFs and optics: optics.md
      - System identification: identify.md
      - Conventions: conventions.md
  - Results:
      - Reproducing the paper: paper.md
      - Stray light that changes: stray-motion.md
      - Benchmarks: benchmarks.md
      - Limits: limits.md
  - API reference:
      - Overview: api/index.md
      - "blur_env: the env": api/blur_env/env.md
      - "blur_env: plant and timing": api/blur_env/plant.md
      - "blur_env: camera": api/blur_env/camera.md
      - "blur_env: optics": api/blur_env/optics.md
      - "blur_env: disturbances": api/blur_env/disturbance.md
      - "blur_env: configs, files, videos": api/blur_env/files.md
      - "blur_env: errors and checks": api/blur_env/validation.md
      - "estimators: top level": api/estimators/index.md
      - "estimators.core": api/estimators/core.md
      - "estimators.moments": api/estimators/moments.md
      - "estimators.ibe": api/estimators/ibe.md
      - "estimators.wrappers": api/estimators/wrappers.md
      - "estimators.recording": api/estimators/recording.md
      - "estimators.sysid": api/estimators/sysid.md
      - "estimators.control": api/estimators/control.md
      - "estimators.experiments": api/estimators/experiments.md
      - "estimators.cli": api/estimators/cli.md
  - Development: contributing.md
  - Changelog: changelog.md
  - Citation: citation.md

plugins:
  - search
  # the task card (docs/task.md) shows TipTiltMirrorEnv's docstring beside its API page: a
  # cross-reference goes to the page nearest the one it is on
  - autorefs:
      resolve_closest: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [../src]
          options:
            docstring_style: google
            # parameters without a type in the docstring take the signature's annotation; where
            # the signature has none, griffe would warn on every such parameter
            docstring_options:
              warn_missing_types: false
            docstring_section_style: list
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_if_no_docstring: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            summary: true

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - md_in_html
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
