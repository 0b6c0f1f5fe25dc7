"""``python -m torchrl_test.viz``: the episode viewer's command line (:mod:`torchrl_test.viz.cli`)."""

from torchrl_test.viz.cli import main

if __name__ == "__main__":
    main()
