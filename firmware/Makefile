# The reference firmware: the library, the Linux stand-in robot, the fuzzer, the Cortex-M4F size build.
#
#   make                 build/swarm-fw-standin and build/swarm-fw-fuzz (host C compiler)
#   make fuzz-asan       the fuzzer under AddressSanitizer + UndefinedBehaviorSanitizer
#   make m4f-size        the library for a Cortex-M4F (arm-none-eabi-gcc), and its size; the e-puck2
#                        skeleton port (ports/epuck2) compiled too
#   make clean
#
# The MAVLink C headers are generated into build/mavlink by pymavlink's mavgen from
# ../runtime/links/dialect/swarm.xml (the repository's Python environment must be active).
# The tests build the same sources through sim_bridge/sil/fitl/firmware_build.py, which keeps
# these lists in step (tests/firmware/test_generated.py).

ROOT := ..
BUILD ?= build
CC ?= cc
PYTHON ?= python3
ARM_CC ?= arm-none-eabi-gcc
ARM_SIZE ?= arm-none-eabi-size

LIB_SRCS := src/fw_core.c src/fw_mavlink.c src/fw_can.c src/sha256.c
STANDIN_SRCS := linux/standin.c linux/standin_links.c linux/physics_port.c linux/can_udp.c
FUZZ_SRCS := fuzz/fuzz_fw.c
M4F_SRCS := ports/m4f_size/main.c

WARNINGS := -pedantic -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes -Wmissing-prototypes
INCLUDES := -Iinclude -Isrc -isystem $(BUILD)/mavlink
CFLAGS ?= -O2 -g
HOST_FLAGS := -std=c99 $(WARNINGS) $(CFLAGS) -D_POSIX_C_SOURCE=200809L $(INCLUDES)
SANITIZE := -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
M4F_FLAGS := -std=c99 $(WARNINGS) -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os \
	-ffunction-sections -fdata-sections $(INCLUDES)
M4F_LINK := --specs=nano.specs --specs=nosys.specs -Wl,--gc-sections

HEADERS := $(BUILD)/mavlink/swarm/mavlink.h
SOURCES := $(wildcard src/*.c src/*.h include/*.h linux/*.c linux/*.h fuzz/*.c)

.PHONY: all standin fuzz fuzz-asan m4f-size clean

all: standin fuzz

standin: $(BUILD)/swarm-fw-standin
fuzz: $(BUILD)/swarm-fw-fuzz
fuzz-asan: $(BUILD)/swarm-fw-fuzz-asan

$(HEADERS): $(ROOT)/runtime/links/dialect/swarm.xml
	PYTHONPATH=$(ROOT) $(PYTHON) -c "from pathlib import Path; \
	from sim_bridge.sil.fitl.firmware_build import generate_mavlink_headers as g; g(Path('$(BUILD)/mavlink'))"

$(BUILD)/swarm-fw-standin: $(HEADERS) $(SOURCES)
	$(CC) $(HOST_FLAGS) $(LIB_SRCS) $(STANDIN_SRCS) -o $@ -lm

$(BUILD)/swarm-fw-fuzz: $(HEADERS) $(SOURCES)
	$(CC) $(HOST_FLAGS) $(LIB_SRCS) $(FUZZ_SRCS) -o $@ -lm

$(BUILD)/swarm-fw-fuzz-asan: $(HEADERS) $(SOURCES)
	$(CC) -std=c99 $(WARNINGS) $(SANITIZE) -D_POSIX_C_SOURCE=200809L $(INCLUDES) $(LIB_SRCS) $(FUZZ_SRCS) -o $@ \
		-lm -fsanitize=address,undefined

# Three builds: MAVLink only, CAN only, both; each linked with HAL stubs and --gc-sections, so
# the sizes are what a robot's flash holds of the library (plus a few bytes of stubs).
m4f-size: $(HEADERS) $(SOURCES)
	$(ARM_CC) $(M4F_FLAGS) -DSWARM_FW_NO_CAN $(LIB_SRCS) $(M4F_SRCS) $(M4F_LINK) -o $(BUILD)/m4f-mavlink.elf -lm
	$(ARM_CC) $(M4F_FLAGS) -DSWARM_FW_NO_MAVLINK $(LIB_SRCS) $(M4F_SRCS) $(M4F_LINK) -o $(BUILD)/m4f-can.elf -lm
	$(ARM_CC) $(M4F_FLAGS) $(LIB_SRCS) $(M4F_SRCS) $(M4F_LINK) -o $(BUILD)/m4f-both.elf -lm
	$(ARM_CC) $(M4F_FLAGS) -c ports/epuck2/hal_epuck2.c -o $(BUILD)/hal_epuck2.o
	$(ARM_SIZE) $(BUILD)/m4f-mavlink.elf $(BUILD)/m4f-can.elf $(BUILD)/m4f-both.elf

clean:
	rm -rf $(BUILD)
