"""Readers and writers of the raw capture formats and of the project's artefacts."""
