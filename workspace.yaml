load_from:
  - python_module:
      module_name: emdb_assets.definitions
      location_name: emdb_pipeline
