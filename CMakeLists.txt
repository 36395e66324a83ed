cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(SlicerDC2)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/dc2-project/dc2/blob/main/docs/slicer.md")
set(EXTENSION_CATEGORY "Ultrasound")
set(EXTENSION_CONTRIBUTORS "DC2 developers")
set(EXTENSION_DESCRIPTION "Sensorless freehand 3D ultrasound reconstruction (DC2-Net): a 3D volume, the prostate segmentation and the probe trajectory from a 2D sweep without a tracker. The computation runs in a separate Python process (dc2core).")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/dc2-project/dc2/main/SlicerDC2/Resources/Icons/SlicerDC2.png")
set(EXTENSION_SCREENSHOTURLS "")
# SlicerIGSIO is what loads PLUS sequence metafiles (.igs.mha) into Slicer as sequences.
# SlicerDC2 itself runs without it (a .seq.nrrd, a volume, or a file picked directly),
# so it is not a hard build dependency; docs/slicer.md tells users to install it for .igs.mha.
set(EXTENSION_DEPENDS "NA")

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(SlicerDC2)

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
