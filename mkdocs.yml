site_name: pitorch
site_description: Self-organizing robot controllers by gradient ascent on the predictive information of their sensor stream, in PyTorch.
docs_dir: docs
exclude_docs: |
  hooks/
site_dir: site
strict: true

theme:
  name: material
  font: false          # no fonts fetched from Google: the site works offline
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true

# maths typeset by MathJax, served from the site itself (docs/hooks/mathjax.py): it renders with no network
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-mml-chtml.js

hooks:
  - docs/hooks/api_sources.py
  - docs/hooks/mathjax.py

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [build/api-src]   # written by docs/hooks/api_sources.py
          options:
            extensions:
              - docs/hooks/griffe_rest.py:RestMarkup   # reST roles and math blocks, read as Markdown
              - docs/hooks/griffe_rest.py:RepositoryPaths   # "Source code in" names the repository's file
            docstring_style: google
            docstring_options:
              # the docstrings give types in words and shapes ((B, n), (P, m, n)), and document parameters
              # that share a meaning on one line ("batch, generator: ..."): neither is a broken reference
              warn_missing_types: false
              warn_unknown_params: false
            show_source: true
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            show_if_no_docstring: false
            filters: ["!^_"]
            heading_level: 2

validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: ignore
    unrecognized_links: warn

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - The paper's equations in code: equations.md
  - The learning rules: rules.md
  - The experiments: experiments.md
  - Bodies: bodies.md
  - Muscles and overactuation: muscles.md
  - How the defaults were chosen: defaults.md
  - Populations and studies: populations.md
  - TensorBoard tags: tensorboard.md
  - Exploration for RL: rl.md
  - Reliability: reliability.md
  - Numerics: numerics.md
  - Performance: performance.md
  - Development:
      - development.md
      - Mutation testing: mutation.md
  - API reference:
      - pitorch: api/pitorch.md
      - pitorch.optim: api/optim.md
      - pitorch.xp: api/backends.md
      - pitorch.models: api/models.md
      - pitorch.train: api/train.md
