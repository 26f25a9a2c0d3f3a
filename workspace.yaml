load_from:
  - python_module:
      module_name: kneenav_pipeline.definitions
      working_directory: .
      location_name: kneenav_pipeline
