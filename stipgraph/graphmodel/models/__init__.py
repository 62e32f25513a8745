"""The networks and fitted estimators of stage two; `graphmodel.settings.registry` names them."""
