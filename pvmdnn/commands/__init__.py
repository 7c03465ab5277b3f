"""The command-line programs (``pvmdnn-fit``, ``pvmdnn-test``, ``pvmdnn-ers``, ``pvmdnn-simulate``,
``pvmdnn-report``, ``pvmdnn-evaluate``, ``pvmdnn-imitate``, ``pvmdnn-benchmark``; ``scripts/*.py`` in a
checkout). Each module has ``main(argv)``, which raises on bad input, and ``run()``, the console entry
point that reports such errors on one line."""
