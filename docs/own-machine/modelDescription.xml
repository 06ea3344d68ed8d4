<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="dc_motor"
  guid="{6f1f5b2e-9c1d-4a77-b0a4-3d2c8e5f7a10}"
  description="DC motor speed drive: armature circuit (R, L, back EMF k_t w) and rotor (J, viscous friction b); input the armature voltage, outputs speed and current"
  author="hilcan worked example (docs/own-machine.md)"
  version="1.0"
  generationTool="hand-written C99 (docs/own-machine/dc_motor.c)"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="dc_motor"
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="false"
    canSerializeFMUstate="false"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="dc_motor.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="A"><BaseUnit A="1"/></Unit>
    <Unit name="H"><BaseUnit kg="1" m="2" s="-2" A="-2"/></Unit>
    <Unit name="N.m.s/rad"><BaseUnit kg="1" m="2" s="-1" rad="-1"/></Unit>
    <Unit name="N.m/A"><BaseUnit kg="1" m="2" s="-2" A="-1"/></Unit>
    <Unit name="Ohm"><BaseUnit kg="1" m="2" s="-3" A="-2"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="kg.m2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="rad/s"><BaseUnit s="-1" rad="1"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logStatusError" description="calls refused: wrong state, bad values"/>
  </LogCategories>

  <DefaultExperiment startTime="0.0" stopTime="1.0" stepSize="0.002"/>

  <ModelVariables>
    <!-- index 1 --> <ScalarVariable name="R_Ohm" valueReference="0" causality="parameter" variability="fixed" initial="exact" description="armature resistance">
      <Real unit="Ohm" min="0" start="1.0"/>
    </ScalarVariable>
    <!-- index 2 --> <ScalarVariable name="L_H" valueReference="1" causality="parameter" variability="fixed" initial="exact" description="armature inductance">
      <Real unit="H" min="0" start="0.001"/>
    </ScalarVariable>
    <!-- index 3 --> <ScalarVariable name="k_t_N_m_per_A" valueReference="2" causality="parameter" variability="fixed" initial="exact" description="torque constant (= back EMF constant, V.s/rad, in SI)">
      <Real unit="N.m/A" min="0" start="0.05"/>
    </ScalarVariable>
    <!-- index 4 --> <ScalarVariable name="J_kg_m2" valueReference="3" causality="parameter" variability="fixed" initial="exact" description="rotor and load inertia">
      <Real unit="kg.m2" min="0" start="0.0001"/>
    </ScalarVariable>
    <!-- index 5 --> <ScalarVariable name="b_N_m_s_per_rad" valueReference="4" causality="parameter" variability="fixed" initial="exact" description="viscous friction">
      <Real unit="N.m.s/rad" min="0" start="0.0001"/>
    </ScalarVariable>
    <!-- index 6 --> <ScalarVariable name="u_V" valueReference="5" causality="input" variability="continuous" description="armature voltage (the drive's supply is +-24 V)">
      <Real unit="V" min="-24" max="24" start="0.0"/>
    </ScalarVariable>
    <!-- index 7 --> <ScalarVariable name="speed_rad_s" valueReference="6" causality="output" variability="continuous" initial="calculated" description="rotor speed">
      <Real unit="rad/s"/>
    </ScalarVariable>
    <!-- index 8 --> <ScalarVariable name="current_A" valueReference="7" causality="output" variability="continuous" initial="calculated" description="armature current">
      <Real unit="A"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="7" dependencies=""/>
      <Unknown index="8" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="7" dependencies=""/>
      <Unknown index="8" dependencies=""/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
