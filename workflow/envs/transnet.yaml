# Software for every rule (snakemake --sdm conda). The pins are environment.txt's.
channels:
  - conda-forge
dependencies:
  - python=3.12
  - pip
  - pip:
      - -r ../../environment.txt
