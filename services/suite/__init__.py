"""The scenario suite (``natnav bench suite``): every shipped scenario of the suite run
offline through the same cores as the live stack (hw_sim -> extractor -> localizer ->
the one scorer), one table. docs/scenarios.md holds the table as measured."""
